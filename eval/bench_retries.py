"""What the pedestrian executor's fall retries cost: one batched rollout of N held-out 10 s paths, then
`executor.retry_falls` on the pedestrians that fell (up to --retries more tries each), cold and warm.

    python eval/bench_retries.py --sizes 1024 4096 [--backend mjx|native] [--retries 2] [--out FILE.json]

Per size: first rollout cold (jit compile included) and warm, the retry batch (how many tries, seconds),
falls before and after, and E_f before and after. On MJX the retry batch reuses the first rollout's
compiled shape up to executor.RETRY_SHARED_BATCH; above it, its first call compiles a new shape.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from pedestrian_eval import heldout_paths  # noqa: E402

from chatdyn.pedestrian import executor  # noqa: E402


def bench(policy, n: int, seconds: float, retries: int, backend: str, seed: int) -> dict:
    paths = heldout_paths(n, seconds, seed)
    key = jax.random.PRNGKey(seed)
    times = []
    for _ in range(2):  # cold, then warm
        t0 = time.perf_counter()
        rec = executor.rollout(policy, list(paths), key, backend=backend)
        times.append(time.perf_counter() - t0)
    L = paths.shape[1]  # frames past the paths' end are padding: falls there do not count
    fell = rec["fell"][:, :L].any(axis=1)
    retry_times = []
    for _ in range(2):
        t0 = time.perf_counter()
        out, kept = executor.retry_falls(policy, list(paths), key, rec, retries, backend=backend)
        retry_times.append(time.perf_counter() - t0)

    def ef(r):
        return float(np.linalg.norm(r["xpos"][:, :L, 0, :2] - paths, axis=-1).mean())

    return {"paths": n, "rollout_cold_s": times[0], "rollout_warm_s": times[1],
            "retry_tries": int(fell.sum()) * retries,
            "retry_first_s": retry_times[0], "retry_warm_s": retry_times[1], "falls_first": int(fell.sum()),
            "falls_after": int(out["fell"][:, :L].any(axis=1).sum()), "upright_on_retry": int((kept > 0).sum()),
            "E_f_first": ef(rec), "E_f_after": ef(out)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--retries", type=int, default=executor.RETRIES)
    ap.add_argument("--backend", choices=["mjx", "native"], default="mjx")
    ap.add_argument("--weights", type=Path, default=executor.WEIGHTS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    policy = executor.load_policy(args.weights)
    rows = []
    for n in args.sizes:
        rows.append(bench(policy, n, args.seconds, args.retries, args.backend, args.seed))
        print(json.dumps(rows[-1]), flush=True)
        if args.out:  # after each size, so a call cut short keeps what it measured
            args.out.write_text(json.dumps({"device": str(jax.devices()[0]), "backend": args.backend,
                                            "retries": args.retries, "seconds": args.seconds, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
