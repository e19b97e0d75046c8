"""The offline planner: instruction -> oracle answer and guide -> actor answer, with no network.

It stands in for the language model and produces the *same* JSON answers (validated by the same
schemas in prompts/), so everything after the answers is shared with the LLM path. Understanding is
a lexicon of actors, movements, interactions, behaviours and placement phrases, matched on lemmas
with typo-tolerant (difflib) token matching; the sentence is split into clauses at connectives and
every clause must yield something the lexicon knows. A clause that does not raises PlanError naming
the clause and listing what is understood — it never guesses silently. Interpretations that fill a
gap (a default movement for an agent that is only mentioned, a read-as for a typo) are reported in
the oracle answer's notes.

`OfflineLLM` offers the `complete_json(messages, schema, validate, name)` method of the real client,
so the agents module asks it exactly as it asks a server.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass, field
from typing import Any

import orjson

from ..errors import PlanError
from .agents import PLACE_RELATIONS

# ------------------------------------------------------------------------------------------ lexicon

VEHICLE_NOUNS = {
    "car": "car", "sedan": "car", "suv": "car", "hatchback": "car", "coupe": "car", "jeep": "car", "automobile": "car",
    "vehicle": "car", "auto": "car", "convertible": "car", "ambulance": "van", "minivan": "van", "limousine": "car",
    "taxi": "taxi", "cab": "taxi", "taxicab": "taxi", "uber": "taxi",
    "truck": "truck", "lorry": "truck", "pickup": "truck", "semi": "truck", "trailer": "truck", "tanker": "truck",
    "bus": "bus", "coach": "bus", "minibus": "bus", "shuttle": "bus", "tram": "bus",
    "van": "van",
    "motorcycle": "motorcycle", "motorbike": "motorcycle", "scooter": "motorcycle", "moped": "motorcycle",
    "motorcyclist": "motorcycle", "biker": "motorcycle", "driver": "car", "motorist": "car", "tractor": "truck", "firetruck": "truck", "limo": "car",
    "roadster": "car", "wagon": "car", "estate": "car", "hearse": "car", "campervan": "van", "rv": "van",
    "dumptruck": "truck", "trolleybus": "bus", "microbus": "bus", "moto": "motorcycle",
    "bicycle": "bicycle", "bike": "bicycle", "cyclist": "bicycle",
}
PEDESTRIAN_NOUNS = {
    "pedestrian": "adult", "person": "adult", "rider": "adult", "man": "adult", "woman": "adult", "lady": "adult", "gentleman": "adult",
    "guy": "adult", "adult": "adult", "walker": "adult", "jogger": "adult", "runner": "adult", "student": "adult",
    "tourist": "adult", "worker": "adult", "businessman": "adult", "businesswoman": "adult", "passerby": "adult",
    "mother": "adult", "father": "adult", "mom": "adult", "dad": "adult", "friend": "adult", "someone": "adult",
    "somebody": "adult", "officer": "adult", "policeman": "adult", "policewoman": "adult", "grandma": "adult",
    "grandpa": "adult", "grandmother": "adult", "grandfather": "adult", "stranger": "adult", "shopper": "adult",
    "commuter": "adult", "teenager": "adult", "teen": "adult", "couple": "adult", "traveler": "adult",
    "traveller": "adult", "elder": "adult", "neighbor": "adult", "neighbour": "adult", "people": "adult",
    "child": "child", "kid": "child", "boy": "child", "girl": "child", "toddler": "child", "schoolboy": "child",
    "schoolgirl": "child", "son": "child", "daughter": "child", "brother": "child", "sister": "child",
    "grandson": "child", "granddaughter": "child", "schoolchild": "child", "schoolkid": "child", "baby": "child", "youngster": "child", "pupil": "child",
    "passenger": "adult", "customer": "adult", "client": "adult", "visitor": "adult", "resident": "adult",
    "cop": "adult", "nurse": "adult", "doctor": "adult", "senior": "adult", "pensioner": "adult", "youth": "adult",
    "wife": "adult", "husband": "adult", "boyfriend": "adult", "girlfriend": "adult", "colleague": "adult",
    "coworker": "adult", "classmate": "adult", "uncle": "adult", "aunt": "adult", "individual": "adult",
    "dude": "adult", "chap": "adult", "fellow": "adult", "bystander": "adult", "onlooker": "adult", "hiker": "adult",
    "skater": "adult", "athlete": "adult", "musician": "adult", "waiter": "adult", "postman": "adult",
    "mailman": "adult", "courier": "adult", "guard": "adult", "vendor": "adult", "partner": "adult",
}
GENERIC_VEHICLE = {"vehicle", "auto", "automobile"}
GENERIC_PEDESTRIAN = {"pedestrian", "person", "someone", "somebody", "people", "adult", "walker", "passerby"}
# Multi-word places that contain an actor word but name no actor.
PLACE_COMPOUNDS = [
    ("pedestrian crossing", "crosswalk"), ("zebra crossing", "crosswalk"), ("bus stop", "busstop"),
    ("bus lane", "buslane"), ("bike lane", "bikelane"), ("car park", "carpark"), ("parking lot", "carpark"),
    ("stop sign", "stopsign"), ("stop line", "stopline"), ("traffic light", "trafficlight"),
    ("traffic lights", "trafficlight"), ("traffic signal", "trafficlight"), ("side street", "sidestreet"),
    ("side road", "sidestreet"), ("parking space", "parkingspot"), ("parking spot", "parkingspot"),
]
COLORS = {"red", "blue", "white", "black", "silver", "grey", "gray", "green", "yellow", "orange", "brown", "purple",
          "pink", "dark", "golden", "beige"}
ADJECTIVES = COLORS | {
    "big", "small", "large", "little", "huge", "tiny", "heavy", "long", "short", "tall", "old", "young", "elderly",
    "new", "shiny", "parked", "stationary", "slow", "fast", "speeding", "oncoming", "waiting", "moving", "delivery",
    "police", "school", "sports", "race", "fire", "electric", "city", "local", "blind", "lone", "single", "nearby",
    "other", "second", "first", "third", "fourth", "last", "front", "rear", "leading", "lead", "middle", "pickup",
    "male", "female", "cheerful", "tired", "busy", "drunk", "happy", "angry", "careful", "distracted", "impatient",
    "sleepy", "lost", "slowmoving", "broken", "stalled", "idle", "double", "cement", "garbage", "dump", "fuel",
    "cargo", "elderly", "silver", "bright", "battered", "rusty", "muddy", "sleek", "hatchback", "yellowish", "compact", "luxury", "family", "mail",
}
ORDINALS = {"first": 0, "second": 1, "third": 2, "fourth": 3, "last": -1}
NUMBER_WORDS = {"two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8, "nine": 9, "ten": 10,
                "2": 2, "3": 3, "4": 4, "5": 5, "6": 6, "7": 7, "8": 8, "9": 9, "10": 10, "both": 2}
VAGUE_COUNTS = {"several": 3, "few": 3, "group": 3, "some": 2, "pair": 2, "couple": 2, "bunch": 3}
DETERMINERS = {"a", "an", "the", "another", "this", "that", "these", "those", "one", "some", "its", "his", "her",
               "their", "each", "every", "any", "my", "our", "your", "second", "other"}
PRONOUNS_SINGULAR = {"it", "he", "she", "him", "her", "itself", "himself", "herself"}
PRONOUNS_PLURAL = {"they", "them", "themselves"}
SPEED_UP = {"quickly", "fast", "rapidly", "hurriedly", "swiftly", "briskly", "hastily", "speedily", "quick"}
SLOW_DOWN_ADV = {"slowly", "leisurely", "gently", "cautiously", "carefully", "lazily", "unhurriedly", "casually", "slow"}
STOPWORDS = {"a", "an", "the", "and", "or", "of", "to", "in", "on", "at", "by", "for", "with", "from", "into", "onto",
             "is", "are", "was", "were", "be", "being", "been", "then", "while", "as", "that", "which", "who", "whose",
             "it", "its", "there", "here", "this", "these", "those", "very", "just", "also", "so", "too", "up", "down",
             "off", "out", "over", "under", "after", "before", "when", "where", "way", "side", "road", "street",
             "lane", "lanes", "its", "their", "his", "her", "some", "them", "they", "he", "she", "him", "one", "other",
             "each", "all", "both", "not", "no", "than", "about", "around", "through", "across", "along", "behind",
             "ahead", "toward", "towards", "past", "next", "near", "beside", "alongside", "front", "back", "again",
             "now", "still", "slightly", "little", "bit", "scene", "simulation", "another", "does", "do", "has",
             "have", "had", "will", "would", "can", "could", "should", "may", "might", "must", "shall", "own",
             "main", "busy", "city", "town", "avenue", "corner", "block", "area", "middle", "centre", "center"}
CONNECTIVE_WORDS = {"then", "while", "whilst", "meanwhile", "as", "and", "but", "after", "before", "when", "afterwards",
                    "simultaneously", "also", "later", "finally", "next", "until", "whereas"}

# Lemma forms the suffix rules cannot reach.
IRREGULAR = {
    "went": "go", "goes": "go", "gone": "go", "going": "go", "took": "take", "taken": "take", "made": "make",
    "drove": "drive", "driven": "drive", "ran": "run", "running": "run", "stood": "stand", "overtook": "overtake",
    "overtaken": "overtake", "came": "come", "sat": "sit", "sitting": "sit", "men": "man", "women": "woman",
    "children": "child", "schoolchildren": "schoolchild", "people": "people", "persons": "person", "buses": "bus", "busses": "bus", "lorries": "lorry",
    "taxis": "taxi", "passersby": "passerby", "gave": "give", "given": "give", "got": "get", "gotten": "get",
    "let": "let", "lets": "let", "letting": "let", "swung": "swing", "held": "hold", "spoke": "speak",
    "stopped": "stop", "stopping": "stop", "patted": "pat", "patting": "pat", "jogging": "jog", "jogged": "jog",
    "chatting": "chat", "shopping": "shop", "cut": "cut", "cutting": "cut", "shuffling": "shuffle",
    "u-turn": "uturn", "uturns": "uturn", "waiting": "wait", "parked": "park", "parking": "park",
    "ahead": "ahead", "across": "across", "stops": "stop", "pulls": "pull", "pulled": "pull", "pulling": "pull",
    "merging": "merge", "merged": "merge", "driving": "drive", "moving": "move", "crossing": "cross",
    "walking": "walk", "turning": "turn", "passing": "pass", "leaves": "leave", "left": "left", "lying": "lie",
    "wearing": "wear", "bumped": "bump", "bumping": "bump", "hugging": "hug", "texting": "text", "dancing": "dance",
}

# Verbs that make a vehicle or pedestrian go somewhere (a default when no specific movement is said).
VEHICLE_MOTION = {"drive", "go", "travel", "cruise", "move", "ride", "roll", "proceed", "continue", "head", "come",
                  "approach", "advance", "speed", "race", "zoom", "accelerate", "rush", "hurry", "enter", "leave",
                  "exit", "pass", "cross", "navigate", "motor", "barrel", "whiz", "pootle", "coast", "carry", "keep"}
PEDESTRIAN_MOTION = {"walk", "stroll", "wander", "amble", "saunter", "jog", "run", "hike", "pace", "march", "hurry",
                     "promenade", "go", "move", "head", "rush", "dash", "sprint", "trot", "step", "shuffle",
                     "stride", "trudge", "tread", "limp", "skip", "meander", "roam", "travel", "come", "proceed",
                     "continue", "approach", "race", "mosey", "ramble", "plod", "tiptoe", "toddle"}
RUN_VERBS = {"run", "jog", "dash", "sprint", "rush", "hurry", "race", "trot"}
STROLL_VERBS = {"stroll", "amble", "saunter", "wander", "meander", "mosey", "shuffle", "trudge", "plod", "limp",
                "tiptoe", "toddle", "ramble"}
BEHAVIOR_VERBS = {
    "wave", "talk", "call", "phone", "text", "look", "glance", "read", "drink", "eat", "smoke", "dance", "jump",
    "clap", "point", "stretch", "carry", "hold", "check", "laugh", "shout", "sing", "chat", "argue", "yawn",
    "gesture", "nod", "shrug", "scratch", "listen", "browse", "scroll", "hop", "cheer", "cry", "cough",
    "sneeze", "wear", "push_stroller", "whistle", "kick", "throw", "catch", "bounce", "juggle", "film",
    "photograph", "take_photo", "tie", "search", "stumble", "hail", "signal", "greet", "smile", "frown",
    "play", "lean", "kneel", "crouch", "squat", "bend", "pick", "peer", "watch", "observe", "stare", "yell",
    "scream", "type", "sip", "munch", "chew", "hum", "rummage", "fidget", "stagger", "sway", "shiver", "shake",
    "bow", "salute", "beckon",
}
# Placement and manner words the lexicon knows but that are not movements.
KNOWN_EXTRA = {
    "left", "right", "straight", "lane", "intersection", "junction", "crossroad", "crossroads", "kerb", "curb",
    "roadside", "shoulder", "sidewalk", "pavement", "footpath", "crosswalk", "road", "street", "oncoming",
    "opposite", "direction", "behind", "front", "ahead", "beside", "alongside", "next", "near", "toward", "towards",
    "other", "around", "across", "along", "past", "through", "forward", "arm", "shoulder", "back", "while", "then",
    "slowly", "quickly", "fast", "slow", "speed", "uturn", "180", "perpendicular", "side", "traffic", "way",
}


def _forms(lemma: str) -> set[str]:
    """Inflected forms of a word (for typo matching against what people actually write)."""
    out = {lemma, lemma + "s", lemma + "es", lemma + "ed", lemma + "ing", lemma + "d"}
    if lemma.endswith("e"):
        out |= {lemma[:-1] + "ing", lemma + "d"}
    if lemma.endswith("y"):
        out |= {lemma[:-1] + "ies", lemma[:-1] + "ied"}
    if re.match(r".*[^aeiou][aeiou][bdgkmnprt]$", lemma):
        out |= {lemma + lemma[-1] + "ing", lemma + lemma[-1] + "ed"}
    return out


# ------------------------------------------------------------------------------------ movement patterns
# A pattern is a space-separated token list: `a|b` alternatives, `~` up to 3 free words, `@` an actor
# mention (captured as the target), `?w` an optional word. Patterns are tried in order; earlier wins.


@dataclass(frozen=True)
class Pattern:
    intent: str  # movement, interaction, "stop_for", "pick_up", ...
    text: str
    applies: str = "any"  # vehicle | pedestrian | any
    extra: tuple = ()


def _p(intent, texts, applies="any", *extra):
    return [Pattern(intent, t, applies, tuple(extra)) for t in texts]


_TURN_VERBS = "turn|go|head|swing|veer|bear|hang|take|make|steer|hook|cut|bend|curve|swerve|drive|continue|proceed"
_LC_VERBS = "change|switch|move|merge|shift|cut|swerve|slide|drift|veer|pull|go|get|steer|enter|head|swap|weave|ease|nudge"

# Passive voice: "followed by a car" (the captured agent acts on the owner). Read as movements, and
# as placements too, so that their "by @" is not taken for "near @".
PASSIVE_PATTERNS: list[Pattern] = [
    *_p("by:chase", ["is|are|get ?being chase|pursue by @", "chase|pursue by @"]),
    *_p("by:follow", ["is|are|get ?being follow|tail|trail|tailgate by @", "follow|tail|trail|tailgate by @"]),
    *_p("by:overtake", ["is|are|get ?being overtake|pass by @", "overtake|pass by @"], "vehicle"),
    *_p("by:push", ["is|are|get ?being push|shove|nudge by @", "push|shove|nudge by @"], "pedestrian"),
    *_p("by:pat", ["is|are|get ?being pat|tap by @", "pat|tap by @"], "pedestrian"),
    *_p("by:pick_up", ["is|are|get ?being pick up by @", "pick up by @"], "pedestrian"),
    *_p("by:drop_off", ["is|are|get ?being drop off by @", "drop off by @", "get|gets|climb out of @",
                        "get|gets|step|steps off @"], "pedestrian"),
]

PATTERNS: list[Pattern] = [
    *PASSIVE_PATTERNS,
    # --- interactions between pedestrians
    *_p("arm_around_shoulder", ["arm around @ shoulder", "arm around @", "arm in arm ?with @", "arm in arm",
                                 "arms around each other", "arm around each other", "arm over @ shoulder",
                                 "put|puts|wrap ~ arm around @", "arm around shoulder", "arm on @ shoulder",
                                 "embrace|hug @ while|and walk", "walk|stroll arm in arm", "arm around ~ shoulder"],
       "pedestrian"),
    *_p("push", ["give @ push|shove|nudge", "push|shove|nudge|jostle|bump|knock|barge|elbow ~ @",
                 "push|shove|nudge|jostle each other", "push|shove|nudge", "bump into @", "knock into @"], "pedestrian"),
    *_p("pat", ["give @ pat|tap", "pat|tap ~ @", "pat|tap each other", "pat|tap ~ back|shoulder",
                "clap @ on ~ shoulder|back"], "pedestrian"),
    # --- vehicles
    *_p("u_turn", ["uturn", "turn|swing|spin around", "turn|head|go|swing back", "reverse ~ direction",
                   "180", "double back", "go back ~ way", "come back ~ way", "about face", "turn round"], "vehicle"),
    *_p("lane_change_left", [f"{_LC_VERBS} ~ left lane", f"{_LC_VERBS} ~ lane|lanes ~ left", "lane change ~ left",
                             "left lane change", "merge|shift|swerve|veer|drift|move|slide|cut|change|switch|nudge left",
                             "change|switch lane|lanes left", "into|onto|to left lane", "over to left",
                             "move|get over ~ left"], "vehicle"),
    *_p("lane_change_right", [f"{_LC_VERBS} ~ right lane", f"{_LC_VERBS} ~ lane|lanes ~ right", "lane change ~ right",
                              "right lane change", "merge|shift|swerve|veer|drift|move|slide|cut|change|switch|nudge right",
                              "change|switch lane|lanes right", "into|onto|to right lane", "over to right",
                              "move|get over ~ right"], "vehicle"),
    # no side named (after the sided patterns, which take their words first): whichever lane the road has
    *_p("lane_change", ["change|switch|swap lane|lanes", "lane change"], "vehicle"),
    *_p("pick_up", ["pick|picks @ up", "pick up @", "collect @", "give @ ride|lift", "stop|pull ~ for @ to get in",
                    "let @ get|climb in", "pick up"], "vehicle"),
    *_p("drop_off", ["drop @ off", "drop off @", "let @ out|off", "drop off"], "vehicle"),
    *_p("static", ["is|are|be|stand|sit|remain|stay|wait|was park", "is|are|be parked", "is|are|was|be stop|halt"],
       "vehicle"),
    *_p("pull_over", ["pull|pulls over", "pull up ~ kerb|curb|side|roadside|sidewalk|shoulder",
                      "pull|steer|move|head|go|drift|edge ~ kerb|curb|roadside|shoulder|verge",
                      "pull ~ side", "pull in", "park ~ kerb|curb|side|roadside|shoulder|verge|sidewalk",
                      "stop ~ kerb|curb|side|roadside|shoulder|verge", "come ~ stop ~ kerb|curb|side|roadside",
                      "park", "pull into|onto ~ parkingspot|shoulder|carpark", "parallel park"], "vehicle"),
    *_p("overtake", ["overtake|overtaking ~ @", "overtake", "pass|passe @", "get|go|drive|move|swing|steer|weave|zip|"
                     "zoom|speed|race|overtake ~ around|past @", "pull ahead of @", "pull out ~ around|past @",
                     "get|go ahead of @", "leapfrog @", "outrun|outpace @", "pass ~ on left"], "vehicle"),
    *_p("follow", ["follow|tail|trail|shadow|track|pursue|chase|tailgate ~ @", "drive|go|stay|keep|ride|travel|move|sit|"
                   "stick|remain|continue|cruise|head|roll|queue|trail ~ behind @", "go|drive after @",
                   "behind @ ~ same way", "follow|tail ~ it|them"], "vehicle"),
    *_p("yield", ["yield ~ @", "give way|priority ~ @", "let @ cross|pass|go|walk|through|by",
                  "wait ~ for @", "stop|brake|halt|slow ~ for @", "make way for @", "slow down ~ for @",
                  "slow down to let @", "stop to let @", "give @ right of way", "yield", "give way"], "vehicle"),
    *_p("slow_down", ["slow down", "slow", "decelerate", "brake", "reduce ~ speed", "ease off", "lose speed",
                      "let off gas", "slow to crawl"], "vehicle"),
    *_p("speed_up", ["speed up", "accelerate", "pick up speed", "gain speed", "step on it"], "vehicle"),
    *_p("stop", ["stop", "halt", "come ~ stop|halt|standstill", "brake to ~ stop", "pull up", "stop at", "freeze",
                 "stop short"], "vehicle"),
    *_p("static", ["is|are park", "park", "stationary", "stand still", "sit|remain|stay|wait ~ still|idle|parked|put|place",
                   "idle", "not move", "wait", "stand", "remain", "sit", "stay", "break down", "broke down",
                   "stall"], "vehicle"),
    *_p("turn_left", [f"{_TURN_VERBS} ~ left", "left turn", "left hand turn", "turn leftward", "left at", "hang left",
                      "turn ~ to left"], "vehicle"),
    *_p("turn_right", [f"{_TURN_VERBS} ~ right", "right turn", "right hand turn", "turn rightward", "right at",
                       "hang right", "turn ~ to right"], "vehicle"),
    *_p("straight", ["straight", "go|drive|continue|keep|head|proceed|travel|move|carry|cruise ~ ahead|forward|on",
                     "through ~ intersection|junction|crossroad", "cross ~ intersection|junction|crossroad",
                     "continue", "drive|go along|down|up ~ road|street", "pass through",
                     "toward|towards ~ intersection|junction|crossroad"], "vehicle"),
    # --- pedestrians
    *_p("cross_road", ["cross", "jaywalk", "walk|run|go|hurry|dash|jog|step|rush|stroll|move|head|sprint|make ~ across",
                       "get ~ across", "get|go|walk|run ~ to other side", "reach other side", "cross over",
                       "use ~ crosswalk", "walk ~ over road|street"], "pedestrian"),
    *_p("chase", ["chase|pursue ~ @", "run|hurry|dash|race|rush|sprint ~ after @", "chase each other",
                  "run|race ~ to catch up with @", "catch up with|to @", "chase ~ him|her|them"], "pedestrian"),
    *_p("follow", ["follow|tail|trail|shadow ~ @", "go|walk|jog|stroll ~ after @",
                   "walk|run|stay|keep|jog|stroll|trail ~ behind @", "follow|chase ~ him|her|them",
                   "chase each other", "run|race ~ to catch up with @", "catch up with|to @"], "pedestrian"),
    *_p("static", ["stand", "wait", "stay", "remain", "sit", "idle", "loiter", "linger", "pause", "stop", "halt",
                   "stand still", "stationary", "not move", "wait for", "stand around"], "pedestrian"),
    *_p("walk_sidewalk", ["walk|stroll|jog|run|go|move|wander ~ along|down|up ~ sidewalk|pavement|footpath|street|road",
                          "go for ~ walk|jog|run|stroll", "take ~ walk|stroll", "along sidewalk|pavement"],
       "pedestrian"),
]

# Placement hints: intent -> patterns. `@` captures the agent the hint is relative to.
PLACEMENT_PATTERNS: list[Pattern] = [
    *PASSIVE_PATTERNS,
    *_p("oncoming", ["oncoming", "from ~ opposite direction", "in ~ opposite direction", "other way", "opposite way",
                     "toward|towards @", "come|drive|head toward|towards", "from other side", "facing @"]),
    *_p("crossing", ["from ~ left|right", "from ~ sidestreet|side", "cross traffic", "perpendicular", "cross @ path",
                     "across @ path", "cross path"]),
    # a group one behind another in one lane: each after the first starts behind the one before it
    *_p("queue", ["in ~ queue|line", "queue|queues", "line up", "one behind ~ other", "bumper to bumper",
                  "nose to tail"]),
    *_p("behind", ["behind @", "in back of @", "after @"]),
    *_p("ahead", ["in front of @", "ahead of @"]),
    *_p("beside", ["next to @", "beside @", "alongside @", "with @", "in lane next to @", "side by side ~ @"]),
    *_p("near", ["near @", "close to @", "by @", "at @", "nearby @", "waiting for @"]),
    *_p("opposite_side", ["on other side of ~ road|street", "across ~ road|street from @", "opposite side",
                          "on far side", "across from @"]),
    # places a static agent waits at (start relations without another agent)
    *_p("at_junction", ["at|by|near|on|before ~ intersection|junction|crossroad|crossroads|trafficlight|stopline|"
                        "stopsign|corner|light"]),
    *_p("at_crosswalk", ["at|by|near|before|beside ~ crosswalk"]),
    *_p("lane_left", ["in|on|from|using ~ left lane", "leftmost lane", "inner lane", "fast lane", "overtaking lane"]),
    *_p("lane_right", ["in|on|from|using ~ right lane", "rightmost lane", "outer lane", "slow lane", "kerb lane",
                       "curb lane"]),
]

FROM_SIDE_PATTERNS = [p for p in PLACEMENT_PATTERNS if p.text.startswith("from ~ left|right")]
assert FROM_SIDE_PATTERNS, "the crossing placement 'from ~ left|right' is missing"

SUPPORTED_SUMMARY = (
    "vehicles (car, taxi, truck, bus, van, motorcycle, bicycle) that are parked, go straight, turn left/right, "
    "make a U-turn, change lanes (left/right), overtake, pull over (or pick up / drop off someone), follow, "
    "yield to / slow down, speed up, stop, wait in a queue or wait at a junction or crosswalk; pedestrians "
    "(person, man, woman, child, ...) that stand (also at a corner or crosswalk), walk along "
    "the sidewalk, cross the road, follow/chase someone, push, pat, or walk with an arm around someone's "
    "shoulder, optionally while doing something (waving, talking on the phone, looking around, ...)"
)


_COMPOUND_PHRASE = {}
for _phrase, _token in PLACE_COMPOUNDS:
    _COMPOUND_PHRASE.setdefault(_token, _phrase)

# words a clause may open with before its subject ("meanwhile, a taxi ...")
CLAUSE_OPENERS = frozenset({"there", "is", "are", "also", "then", "now", "suddenly", "first", "next", "meanwhile",
                            "finally", "later", "at", "same", "time", "once", "soon", "immediately", "afterward",
                            "afterwards", "simultaneously"})


def _build_known() -> tuple[set[str], dict[str, str]]:
    words: set[str] = set(VEHICLE_NOUNS) | set(PEDESTRIAN_NOUNS) | ADJECTIVES | KNOWN_EXTRA | VEHICLE_MOTION
    words |= PEDESTRIAN_MOTION | BEHAVIOR_VERBS | SPEED_UP | SLOW_DOWN_ADV | set(NUMBER_WORDS) | set(VAGUE_COUNTS)
    for pat in PATTERNS + PLACEMENT_PATTERNS:
        for tok in pat.text.split():
            for alt in tok.lstrip("?").split("|"):
                if alt not in ("~", "@") and alt.isalpha():
                    words.add(alt)
    forms: dict[str, str] = {}
    for w in sorted(words):
        for f in _forms(w):
            forms.setdefault(f, w)
    for f, w in IRREGULAR.items():
        forms[f] = w
    return words, forms


KNOWN_WORDS, KNOWN_FORMS = _build_known()
_FUZZY_TARGETS = sorted(f for f in KNOWN_FORMS if len(f) >= 5)


# ----------------------------------------------------------------------------------------- tokenize

@dataclass
class Token:
    surface: str  # as written (lower case)
    lemma: str
    corrected: bool = False  # read as something else by typo matching


_ID_RE = re.compile(r"^[a-z]+_\d+$")


def normalise(text: str) -> str:
    t = text.lower().replace("\u2019", "'").replace("\u2018", "'").replace("`", "'")
    t = re.sub(r"\bu[\s-]?turns?\b", " uturn ", t)
    t = re.sub(r"\b180[\s-]?(degrees?|degree turn)?\b", " 180 ", t)
    t = re.sub(r"n't\b", " not", t)
    t = re.sub(r"'s\b|'re\b|'ve\b|'ll\b|'d\b|'m\b|s'\B", " ", t)
    t = t.replace("passer-by", "passerby").replace("passers-by", "passersby").replace("e-scooter", "scooter")
    t = re.sub(r"(?<=[a-z])-(?=[a-z])", " ", t)
    for phrase, repl in PLACE_COMPOUNDS:
        if phrase == "pedestrian crossing":  # "a pedestrian crossing the road" is a person
            t = re.sub(r"\bpedestrian crossing\b(?!\s+(the|a|an|road|street|over|in|at|from|toward|towards|slowly|"
                       r"quickly|carefully|it|there|here|while|and)\b)", " crosswalk ", t)
            continue
        t = re.sub(rf"\b{phrase}\b", f" {repl} ", t)
    t = re.sub(r"\bon foot\b", " ", t)
    return _second_by_position(t)


_AS_PLACEMENT = {"behind": "behind", "in front": "in front of", "ahead": "ahead of"}  # the placement patterns' words
_BY_POSITION = re.compile(r"\bthe (\w+) (behind|in front|ahead)( of)?( it| him| her| them)?\b(?!\s+(?:of|the|a|an|his|her|their)\b)")


def _second_by_position(t: str) -> str:
    """'a car stops and the car behind (it) brakes': a second car, placed behind the first, not the
    first one again (a definite noun would otherwise resolve to it and the second car be lost)."""
    def repl(m):
        noun, where, pronoun = m.group(1), m.group(2), m.group(4)
        if not re.search(rf"\b{noun}\b", t[: m.start()]):
            return m.group(0)  # the first of its kind: 'the car in front stops' introduces it
        return f"another {noun} {_AS_PLACEMENT[where]}{pronoun or ' it'}"
    return _BY_POSITION.sub(repl, t)


def lemma_of(word: str) -> tuple[str, bool]:
    """(lemma, corrected?) of a lower-case word."""
    if _ID_RE.match(word) or not word.isalpha():
        return word, False
    if word in KNOWN_FORMS:
        return KNOWN_FORMS[word], False
    for cand in _suffix_candidates(word):
        if cand in KNOWN_WORDS:
            return cand, False
    if len(word) >= 5 and word not in STOPWORDS:
        close = difflib.get_close_matches(word, _FUZZY_TARGETS, n=1, cutoff=0.86)
        if close:
            return KNOWN_FORMS[close[0]], True
    return word, False


def _suffix_candidates(w: str):
    if w.endswith("ies"):
        yield w[:-3] + "y"
    if w.endswith("es"):
        yield w[:-2]
    if w.endswith("s"):
        yield w[:-1]
    for suf in ("ing", "ed"):
        if w.endswith(suf):
            stem = w[: -len(suf)]
            yield stem
            yield stem + "e"
            if len(stem) > 2 and stem[-1] == stem[-2]:
                yield stem[:-1]
    if w.endswith("ied"):
        yield w[:-3] + "y"


def tokenize(text: str) -> list[Token]:
    out = []
    for raw in re.findall(r"[a-z]+_\d+|[a-z]+|\d+(?:\.\d+)?|[.,;!?:]", normalise(text)):
        lemma, corrected = lemma_of(raw)
        out.append(Token(raw, lemma, corrected))
    return out


# ---------------------------------------------------------------------------------- actor mentions

@dataclass
class Mention:
    """An actor noun phrase in the text."""

    start: int
    end: int  # exclusive token index
    kind: str  # new | definite | pronoun | pronoun_plural | one | other | each_other | id | you
    type: str | None = None  # vehicle | pedestrian
    category: str | None = None
    noun: str | None = None
    adjectives: tuple = ()
    count: int = 1
    surface: str = ""
    ordinal: int | None = None
    refs: list = field(default_factory=list)  # resolved agent ids


def find_mentions(tokens: list[Token], known_ids: set[str] = frozenset()) -> list[Mention]:
    """Actor noun phrases: [det] [number] [adjectives] noun, pronouns, ids, 'one', 'the other'."""
    out: list[Mention] = []
    i, n = 0, len(tokens)
    while i < n:
        t = tokens[i]
        lem = t.lemma
        if _ID_RE.match(t.surface) and (not known_ids or t.surface in known_ids):
            out.append(Mention(i, i + 1, "id", surface=t.surface, refs=[t.surface]))
            i += 1
            continue
        if lem == "you":
            out.append(Mention(i, i + 1, "you", surface="you"))
            i += 1
            continue
        if lem == "each" and i + 1 < n and tokens[i + 1].lemma == "other":
            out.append(Mention(i, i + 2, "each_other", surface="each other"))
            i += 2
            continue
        if lem == "one" and i + 1 < n and tokens[i + 1].lemma == "another":
            out.append(Mention(i, i + 2, "each_other", surface="one another"))
            i += 2
            continue
        m = _noun_phrase(tokens, i)
        if m is not None:
            out.append(m)
            i = m.end
            continue
        if lem == "the" and i + 1 < n and tokens[i + 1].lemma == "other" and not (
                i + 2 < n and tokens[i + 2].lemma in ("side", "way", "direction", "end", "lane", "sidewalk")):
            j = i + 2
            if j < n and tokens[j].lemma == "one":
                j += 1
            out.append(Mention(i, j, "other", surface=" ".join(x.surface for x in tokens[i:j])))
            i = j
            continue
        if lem == "one" and (i + 1 >= n or tokens[i + 1].lemma not in VEHICLE_NOUNS | PEDESTRIAN_NOUNS.keys()):
            if i + 1 < n and tokens[i + 1].lemma == "of":  # "one of them"
                j = i + 2 + (1 if i + 2 < n and tokens[i + 2].lemma in ("them", "the") else 0)
                out.append(Mention(i, j, "one", surface="one of them"))
                i = j
                continue
            out.append(Mention(i, i + 1, "one", surface="one"))
            i += 1
            continue
        if t.surface in PRONOUNS_SINGULAR and not (t.surface == "her" and i + 1 < n and _noun_at(tokens, i + 1)):
            out.append(Mention(i, i + 1, "pronoun", surface=t.surface))
            i += 1
            continue
        if t.surface in PRONOUNS_PLURAL:
            out.append(Mention(i, i + 1, "pronoun_plural", surface=t.surface))
            i += 1
            continue
        i += 1
    # "someone in a pickup truck", "a man on a bicycle", "the driver of a van": the vehicle is the agent
    merged: list[Mention] = []
    for m in out:
        if merged and m.type == "vehicle" and merged[-1].type == "pedestrian" and \
                m.start - merged[-1].end == 1 and tokens[merged[-1].end].surface in ("in", "on", "driving", "riding", "of"):
            m.start = merged[-1].start
            merged[-1] = m
            continue
        merged.append(m)
    return merged


def _noun_at(tokens, j) -> bool:
    return j < len(tokens) and (tokens[j].lemma in VEHICLE_NOUNS or tokens[j].lemma in PEDESTRIAN_NOUNS)


def _noun_phrase(tokens: list[Token], i: int) -> Mention | None:
    n = len(tokens)
    j = i
    det = None
    count = 1
    ordinal = None
    vague = None
    if tokens[j].lemma in DETERMINERS or tokens[j].surface in ("a", "an", "the"):
        det = tokens[j].surface
        j += 1
        if det == "a" and j + 1 < n and tokens[j].surface in ("couple", "pair", "group", "few", "bunch") and \
                tokens[j + 1].surface == "of":
            vague = tokens[j].surface
            j += 2
        elif det == "a" and j < n and tokens[j].surface == "few":
            vague = "few"
            j += 1
    if j < n and tokens[j].surface in ("several", "some", "few") and j + 1 < n and _adj_noun_follows(tokens, j + 1):
        vague = tokens[j].surface
        j += 1
    if j < n and tokens[j].surface in NUMBER_WORDS and tokens[j].surface != "both":
        count = NUMBER_WORDS[tokens[j].surface]
        j += 1
    elif j < n and tokens[j].surface == "both" and j + 1 < n and _adj_noun_follows(tokens, j + 1):
        det = "both"
        count = 2
        j += 1
    adjs = []
    k = j
    while k < n and len(adjs) < 4:
        tk = tokens[k]
        if tk.lemma in VEHICLE_NOUNS or tk.lemma in PEDESTRIAN_NOUNS:
            # A noun used as a modifier of another noun ("police car", "pickup truck", "school bus").
            if k + 1 < n and (tokens[k + 1].lemma in VEHICLE_NOUNS or tokens[k + 1].lemma in PEDESTRIAN_NOUNS) \
                    and tk.surface not in ("people",):
                adjs.append(tk.lemma)
                k += 1
                continue
            break
        if tk.surface in ADJECTIVES or tk.lemma in ADJECTIVES or tk.surface in ORDINALS:
            adjs.append(tk.surface if tk.surface in ADJECTIVES or tk.surface in ORDINALS else tk.lemma)
            k += 1
            continue
        # Unknown words right before a noun are modifiers ("a toyota car", "a sleek sedan").
        if (tk.surface.isalpha() and tk.lemma not in KNOWN_WORDS and tk.surface not in STOPWORDS and k + 1 < n
                and _noun_at(tokens, k + 1) and (det is not None or adjs)):
            adjs.append(tk.surface)
            k += 1
            continue
        break
    if k >= n or not (tokens[k].lemma in VEHICLE_NOUNS or tokens[k].lemma in PEDESTRIAN_NOUNS):
        return None
    noun_tok = tokens[k]
    noun = noun_tok.lemma
    plural = noun_tok.surface != noun and noun_tok.surface not in (noun,) and (
        noun_tok.surface.endswith("s") or noun_tok.surface in ("men", "women", "children", "people"))
    if noun == "people" or noun_tok.surface == "people":
        plural = True
    if noun == "couple":
        plural, count = True, 2
    if vague and count == 1:
        count = VAGUE_COUNTS.get(vague, 2)
    if plural and count == 1 and det != "the":
        count = VAGUE_COUNTS["some"] if vague is None else VAGUE_COUNTS.get(vague, 2)
    if plural and det == "the" and count == 1:
        count = 0  # "the men": every agent of that noun so far
    for a in adjs:
        if a in ORDINALS:
            ordinal = ORDINALS[a]
    typ = "vehicle" if noun in VEHICLE_NOUNS else "pedestrian"
    category = VEHICLE_NOUNS.get(noun) or PEDESTRIAN_NOUNS.get(noun)
    if typ == "pedestrian" and any(a in ("little", "young", "small") for a in adjs) and noun in ("person", "pedestrian"):
        category = "child"
    definite = det in ("the", "this", "that", "these", "those", "its", "his", "her", "their", "both") or \
        (det is None and plural and count == 0)
    kind = "new"
    if definite:
        kind = "definite"
    if det == "another" or "other" in adjs and det != "the":
        kind = "new"
    surface = " ".join(t.surface for t in tokens[i:k + 1])
    if det is None and not plural and count == 1:
        # Bare singular noun ("car turns left", headline style): a new agent unless one exists.
        kind = "bare"
    return Mention(i, k + 1, kind, typ, category, noun, tuple(adjs), count, surface, ordinal)


def _adj_noun_follows(tokens, j) -> bool:
    while j < len(tokens) and (tokens[j].lemma in ADJECTIVES):
        j += 1
    return _noun_at(tokens, j)


# ------------------------------------------------------------------------------------ scene model

@dataclass
class AgentDraft:
    id: str
    type: str
    category: str
    noun: str
    name: str
    adjectives: tuple = ()
    steps: list = field(default_factory=list)  # [(movement, target id | None, extra dict)]
    behaviors: list = field(default_factory=list)
    speed_factor: float = 1.0
    speed_change: int = 0
    run: bool = False
    start_relation: str = "none"
    start_of: str | None = None
    lane: str = "any"
    place: str | None = None  # "at_junction" / "at_crosswalk": where it waits, if it stays put
    implied: list = field(default_factory=list)  # default movements from how others treat it
    group: int | None = None


@dataclass
class SceneDraft:
    agents: list[AgentDraft] = field(default_factory=list)
    interactions: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    groups: list[list[str]] = field(default_factory=list)

    def get(self, aid) -> AgentDraft:
        for a in self.agents:
            if a.id == aid:
                return a
        raise KeyError(aid)

    def new_agent(self, m: Mention) -> AgentDraft:
        if m.type == "vehicle":
            prefix = m.category
        else:
            prefix = "ped"
        n = sum(1 for a in self.agents if a.id.startswith(prefix + "_"))
        name = m.surface if m.count <= 1 else _singular_name(m)
        a = AgentDraft(f"{prefix}_{n}", m.type, m.category, m.noun, name, m.adjectives)
        if "slow" in m.adjectives:
            a.speed_factor = 0.5
        if m.adjectives and any(x in ("fast", "speeding") for x in m.adjectives):
            a.speed_factor = 1.5
        if any(x in ("parked", "stationary", "stalled", "broken", "idle") for x in m.adjectives):
            a.implied.append(("static", None))
        if "oncoming" in m.adjectives:
            a.start_relation = "oncoming"
        self.agents.append(a)
        return a


def _singular_name(m: Mention) -> str:
    return f"one of {m.surface}"


class Understanding:
    """Parses one instruction (oracle mode) or one guide (actor mode, subject 'you')."""

    def __init__(self, text: str, *, actor_mode: bool = False, self_id: str | None = None,
                 self_type: str | None = None, known_ids: set[str] = frozenset()):
        self.text = text
        self.actor_mode = actor_mode
        self.self_id = self_id
        self.self_type = self_type
        self.known_ids = set(known_ids)
        self.scene = SceneDraft()
        self.last_subject: list[str] = []
        self.last_object: str | None = None
        self.clause_opener = ""
        self.id_types: dict[str, str] = {}

    # ------------------------------------------------------------------ clause splitting
    def clauses(self, tokens: list[Token], mentions: list[Mention]) -> list[tuple[int, int]]:
        """Token ranges of clauses: split at sentence punctuation and at connectives that start a new
        clause (a new subject or a new verb phrase)."""
        starts = {m.start for m in mentions}
        cuts = [0]
        n = len(tokens)
        for i, t in enumerate(tokens):
            s = t.surface
            if s in (".", ";", "!", "?", ":"):
                cuts.append(i)
                continue
            if s in ("then", "while", "whilst", "meanwhile", "afterwards", "whereas", "until", "before", "after",
                     "when", "once", "but", "finally", "later", "simultaneously") and i > 0:
                if s in ("after", "before", "until") and self._is_preposition(tokens, mentions, i):
                    continue
                cuts.append(i)
                continue
            if s == "as" and i + 1 < n and (i + 1 in starts) and i > 0:
                cuts.append(i)
                continue
            if s in ("and", ",") and i > 0:
                j = i + 1
                while j < n and tokens[j].surface in ("and", ",", "then", "also"):
                    j += 1
                if j >= n:
                    continue
                # "and" joining two subjects ("a man and a woman walk") is not a clause break.
                if j in starts and self._mention_is_subject_conjunct(tokens, mentions, i, j):
                    continue
                if j in starts or self._starts_verb_phrase(tokens, j):
                    cuts.append(i)
        cuts.append(n)
        spans = []
        cuts = sorted(set(cuts))
        for a, b in zip(cuts[:-1], cuts[1:]):
            while a < b and tokens[a].surface in CONNECTIVE_WORDS | {",", ".", ";", "!", "?", ":", "and"}:
                a += 1
            if a < b:
                spans.append((a, b))
        return spans

    def _is_preposition(self, tokens, mentions, i) -> bool:
        """'after the truck' / 'before the crosswalk' with no verb after the noun phrase."""
        for m in mentions:
            if m.start == i + 1 or (i + 2 < len(tokens) and m.start == i + 2 and tokens[i + 1].surface == "the"):
                nxt = m.end
                return not (nxt < len(tokens) and self._is_verbish(tokens[nxt]))
        return i + 1 < len(tokens) and tokens[i + 1].lemma not in KNOWN_WORDS

    def _mention_is_subject_conjunct(self, tokens, mentions, i, j) -> bool:
        """True when 'X and Y' is a compound subject (no verb between the previous mention and 'and')."""
        prev = [m for m in mentions if m.end <= i]
        if not prev:
            return False
        p = prev[-1]
        between = tokens[p.end:i]
        if any(self._is_verbish(t) for t in between):
            return False
        # the previous mention must itself start the clause (be a subject)
        k = p.start - 1
        while k >= 0 and tokens[k].surface in ("and", ","):
            k -= 1
            earlier = [m for m in mentions if m.end == k + 1]
            if not earlier:
                return False
            k = earlier[0].start - 1
        return k < 0 or tokens[k].surface in (".", ";", "!", "?", ":", "then", "while", "whilst", "meanwhile",
                                               "as", "and", ",", "when", "after", "before", "but", "once")

    def _starts_verb_phrase(self, tokens, j) -> bool:
        t = tokens[j]
        if t.surface in ("then", "also", "finally", "later"):
            return True
        return self._is_verbish(t) and t.lemma not in ADJECTIVES

    def _is_verbish(self, t: Token) -> bool:
        lem = t.lemma
        verbs = VEHICLE_MOTION | PEDESTRIAN_MOTION | BEHAVIOR_VERBS | {
            "turn", "change", "merge", "overtake", "pull", "follow", "yield", "stop", "park", "wait", "stand",
            "cross", "push", "pat", "chase", "slow", "brake", "halt", "make", "take", "give", "let", "pick", "drop",
            "switch", "shift", "swerve", "veer", "tail", "trail", "shove", "tap", "hug", "put", "is", "are",
            "jaywalk", "remain", "stay", "sit", "decelerate", "accelerate", "uturn", "reverse", "pass", "get"}
        return lem in verbs

    # ------------------------------------------------------------------ resolution
    def resolve(self, m: Mention, role: str) -> list[str]:
        """Agent ids a mention refers to, creating agents for new ones."""
        if m.refs and m.kind != "id":
            return list(m.refs)
        refs = self._resolve(m, role)
        m.refs = list(refs)
        if role != "subject" and len(refs) == 1 and m.kind not in ("pronoun", "pronoun_plural"):
            self.last_object = refs[0]
        return refs

    def _resolve(self, m: Mention, role: str) -> list[str]:
        sc = self.scene
        if m.kind == "id":
            aid = m.refs[0]
            if self.actor_mode:
                return [aid]
            return [aid] if any(a.id == aid for a in sc.agents) else []
        if m.kind == "you":
            return [self.self_id] if self.self_id else []
        if m.kind in ("pronoun", "pronoun_plural"):
            if role != "subject" and m.kind == "pronoun" and self.last_object and \
                    self.last_object not in self.current_subject:
                return [self.last_object]
            if role == "subject" and m.kind == "pronoun" and self.clause_opener in ("as", "when", "while", "whilst") \
                    and self.last_object and self.last_object not in self.last_subject:
                return [self.last_object]  # "a car stays behind the bus as it turns left"
            if role == "subject" and self.last_subject:
                return list(self.last_subject) if m.kind == "pronoun_plural" else self.last_subject[:1]
            pool = [a.id for a in sc.agents if a.id not in self.current_subject]
            if pool:
                return [pool[-1]] if m.kind == "pronoun" else pool
            return self.last_subject[:1]
        if m.kind in ("one", "other", "each_other"):
            group = self._last_group()
            if not group:
                return []
            if m.kind == "one":
                return [group[0]]
            if m.kind == "other":
                return [group[1]] if len(group) > 1 else []
            return [g for g in group if g not in self.current_subject][:1] or group[1:2]
        # noun phrases
        matches = [a for a in sc.agents if self._matches(a, m)]
        if m.kind in ("definite", "bare") and matches:
            if m.count == 0:
                return [a.id for a in matches]
            if m.count >= 2:
                return [a.id for a in matches[: m.count]]
            if "other" in m.adjectives:
                others = [a for a in matches if a.id not in self.current_subject]
                if len(matches) > 1:
                    return [(others or matches)[-1].id]
            if m.ordinal is not None:
                if -len(matches) <= m.ordinal < len(matches):
                    return [matches[m.ordinal].id]
            # prefer an agent that is not the current subject (an object refers to someone else)
            if role != "subject":
                others = [a for a in matches if a.id not in self.current_subject]
                if others:
                    return [others[-1].id]
            return [matches[-1].id]
        if m.kind == "definite" and m.count == 0:
            m.count = 2
        created = []
        for _ in range(max(m.count, 1)):
            created.append(sc.new_agent(m).id)
        if len(created) > 1:
            sc.groups.append(created)
        return created

    def _matches(self, a: AgentDraft, m: Mention) -> bool:
        if a.type != m.type:
            return False
        if m.noun in GENERIC_VEHICLE or m.noun in GENERIC_PEDESTRIAN:
            ok = True
        else:
            ok = a.noun == m.noun or (a.category == m.category and m.type == "vehicle" and a.noun in GENERIC_VEHICLE)
            if not ok and m.type == "vehicle" and a.category == m.category:
                ok = True
        if not ok:
            return False
        colours = [x for x in m.adjectives if x in COLORS]
        if colours and not any(c in a.adjectives for c in colours):
            return False
        return True

    def _last_group(self) -> list[str]:
        if self.current_subject and len(self.current_subject) > 1:
            return list(self.current_subject)
        if self.last_subject and len(self.last_subject) > 1:
            return list(self.last_subject)
        return list(self.scene.groups[-1]) if self.scene.groups else []

    # ------------------------------------------------------------------ parse
    def parse(self) -> SceneDraft:
        tokens = tokenize(self.text)
        for t in tokens:
            if t.corrected:
                self.scene.notes.append(f"read '{t.surface}' as '{t.lemma}'")
        if self.actor_mode and self.self_id:
            self.scene.agents.append(AgentDraft(self.self_id, self.self_type or "vehicle", "", "", self.self_id))
            for kid in self.known_ids:
                if kid != self.self_id:
                    self.scene.agents.append(AgentDraft(kid, self.id_types.get(kid, "vehicle"), "", "", kid))
        mentions = find_mentions(tokens, self.known_ids if self.actor_mode else set())
        if not tokens:
            raise PlanError("empty instruction: say who does what, e.g. 'a car turns left at the intersection'")
        self.current_subject: list[str] = []
        spans = self.clauses(tokens, mentions)
        for a, b in spans:
            sub = [m for m in mentions if a <= m.start and m.end <= b]
            self._clause(tokens, a, b, sub)
        self._note_unread(tokens, mentions)
        return self.scene

    def _note_unread(self, tokens, mentions) -> None:
        """Words outside every participant phrase that the vocabulary does not hold played no part
        in the plan: say which ('walks and frobnicates' walks; the note names 'frobnicates')."""
        inside = {k for m in mentions for k in range(m.start, m.end)}
        unread = []
        for k, t in enumerate(tokens):
            if k in inside or not t.surface.isalpha() or len(t.surface) < 2 or t.corrected or t.surface in CLAUSE_OPENERS:
                continue  # single letters: 'T' of 'T-junction'; openers only order the clauses
            if t.lemma in KNOWN_WORDS or t.surface in KNOWN_FORMS or t.surface in STOPWORDS or t.lemma in STOPWORDS:
                continue
            shown = _COMPOUND_PHRASE.get(t.surface, t.surface)  # 'bus stop', not its token 'busstop'
            if shown not in unread:
                unread.append(shown)
        if unread:
            self.scene.notes.append("not read (not in the offline vocabulary): " + ", ".join(f"'{w}'" for w in unread))

    def _clause(self, tokens, a, b, mentions):
        text = " ".join(t.surface for t in tokens[a:b])
        k0 = a - 1
        while k0 >= 0 and tokens[k0].surface in (",", "and"):
            k0 -= 1
        self.clause_opener = tokens[k0].surface if k0 >= 0 else ""
        if a > 0 and tokens[a - 1].surface in ("as", "when", "while", "whilst"):
            self.clause_opener = tokens[a - 1].surface
        # Subject: a mention at the start of the clause (allowing 'there is', 'and', adverbs).
        i = a
        while i < b and tokens[i].surface in CLAUSE_OPENERS:
            i += 1
        subject_mentions = []
        k = 0
        while k < len(mentions) and mentions[k].start == i:
            subject_mentions.append(mentions[k])
            i = mentions[k].end
            k += 1
            if i < b and tokens[i].surface in ("and", ","):
                j = i
                while j < b and tokens[j].surface in ("and", ","):
                    j += 1
                if k < len(mentions) and mentions[k].start == j:
                    i = j
                    continue
            break
        rest_mentions = mentions[k:]
        if subject_mentions:
            self.current_subject = []
            subj: list[str] = []
            for m in subject_mentions:
                subj += self.resolve(m, "subject")
            if not subj:
                raise PlanError(f"cannot tell who '{subject_mentions[0].surface}' is in clause '{text}'")
            self.current_subject = subj
        elif self.last_subject:
            subj = list(self.last_subject)
            self.current_subject = subj
        elif not any(self._is_verbish(t) for t in tokens[a:b]) and not mentions and \
                all(t.lemma in KNOWN_WORDS or t.surface in STOPWORDS or t.lemma in STOPWORDS for t in tokens[a:b]):
            return  # "at the crossroads, ...": a place, said before anyone is named
        else:
            raise PlanError(f"cannot understand clause '{text}': it names no participant I know. "
                            f"I understand {SUPPORTED_SUMMARY}")
        verb_start = i
        # Sub-clauses of object mentions: "a truck turning left", "a woman who is waving", "a man to cross".
        segments = self._split_object_descriptions(tokens, verb_start, b, rest_mentions)
        found_any = bool(subject_mentions) and self._has_copula_only(tokens, verb_start, b, rest_mentions)
        for owner_mention, s0, s1, seg_mentions in segments:
            owners = subj if owner_mention is None else self.resolve(owner_mention, "object")
            found = self._interpret(tokens, s0, s1, seg_mentions, owners, text, owner_mention is not None)
            found_any = found_any or found
        if not found_any:
            understood = SUPPORTED_SUMMARY
            raise PlanError(f"cannot understand clause '{text}': no movement, interaction or behaviour I know. "
                            f"I understand {understood}")
        self.last_subject = subj

    def _has_copula_only(self, tokens, s0, s1, mentions) -> bool:
        """'There is a parked car', 'a bus in the right lane': no verb at all, only a description."""
        words = [t for t in tokens[s0:s1]]
        return not any(self._is_verbish(t) and t.lemma not in ("is", "are") for t in words) and \
            any(self.scene.get(x).implied for x in self.current_subject) if self.current_subject else False

    def _split_object_descriptions(self, tokens, s0, s1, mentions):
        segs = []
        cur_owner, cur_start, cur_mentions = None, s0, []
        for m in mentions:
            j = m.end
            while j < s1 and tokens[j].surface in ("who", "that", "which", "is", "are", "was", "being", "currently",
                                                    "just", "also"):
                j += 1
            is_desc = False
            if j < s1:
                t = tokens[j]
                if t.surface.endswith("ing") and (self._is_verbish(t) or t.lemma in BEHAVIOR_VERBS) and \
                        t.lemma not in ("pass",):
                    is_desc = True
                elif t.surface in ("parked", "stopped", "stalled", "standing", "sitting", "waiting") or \
                        (j > m.end and self._is_verbish(t)):
                    is_desc = True
                elif t.surface == "to" and j + 1 < s1 and self._is_verbish(tokens[j + 1]):
                    is_desc = True
                    j += 1
            # an object NP only: its description runs to the next mention or the end
            if is_desc and m.kind not in ("pronoun", "pronoun_plural", "each_other", "you"):
                cur_mentions.append(m)
                segs.append((cur_owner, cur_start, m.end, cur_mentions))
                cur_owner, cur_start, cur_mentions = m, j, []
            else:
                cur_mentions.append(m)
        segs.append((cur_owner, cur_start, s1, cur_mentions))
        # Description segments end at the clause end; the owner subject's own words come first.
        return [s for s in segs if s[1] < s[2] or s[0] is None]

    # ------------------------------------------------------------------ patterns
    def _interpret(self, tokens, s0, s1, mentions, owners, clause_text, is_description) -> bool:
        """Find movements, interactions, behaviours and hints in tokens[s0:s1] for `owners`."""
        items: list[Any] = []  # lemma strings, or Mention
        positions: list[int] = []
        mi = {m.start: m for m in mentions}
        i = s0
        while i < s1:
            if i in mi:
                items.append(mi[i])
                positions.append(i)
                i = mi[i].end
                continue
            t = tokens[i]
            if t.lemma not in ("a", "an", "the") and t.surface not in (",",):
                items.append(t.lemma)
                positions.append(i)
            i += 1
        if not items:
            return False
        owner_types = {self.scene.get(o).type for o in owners}
        typ = owner_types.pop() if len(owner_types) == 1 else "vehicle"
        negated = any(x in ("not", "never", "without") for x in items if isinstance(x, str))
        used = [False] * len(items)
        found = False
        movements: list[tuple[int, str, Any]] = []
        # "coming from the left" says where an agent comes from; read it before the movements, or
        # "from the left turns right" would read as a left turn
        placement: list[tuple[str, Any]] = []
        for pat in FROM_SIDE_PATTERNS:
            for start, end, target in _match_all(pat.text, items, used):
                for k in range(start, end):
                    used[k] = True
                placement.append((pat.intent, target))
        for pat in PATTERNS:
            if pat.applies not in ("any", typ):
                continue
            for start, end, target in _match_all(pat.text, items, used):
                for k in range(start, end):
                    used[k] = True
                movements.append((start, pat.intent, target))
        if negated and movements:
            raise PlanError(f"cannot plan a negated action in clause '{clause_text}': say what the participant "
                            f"does instead (e.g. 'goes straight' rather than 'does not turn')")
        for pat in PLACEMENT_PATTERNS:
            for start, end, target in _match_all(pat.text, items, used):
                for k in range(start, end):
                    used[k] = True
                before = items[start - 1] if start > 0 else None
                if isinstance(before, Mention) and before.kind not in ("you", "each_other") and \
                        pat.intent in ("behind", "ahead", "beside", "near"):
                    # "the truck in front of it": the phrase places that agent, relative to the owner
                    self._place_object(before, pat.intent, target, owners)
                    continue
                placement.append((pat.intent, target))
        # after the placements took their words ("coming from the left" places, it does not turn)
        turned = [m for m in movements if m[1] in ("turn_left", "turn_right", "lane_change_left", "lane_change_right")]
        stray = [x for k, x in enumerate(items) if isinstance(x, str) and x in ("left", "right") and not used[k]]
        if turned and stray:
            raise PlanError(f"ambiguous clause '{clause_text}': it names both a {turned[0][1].replace('_', ' ')} and "
                            f"'{stray[0]}'; say one direction per movement (e.g. 'turns left, then turns right')")
        # manner words
        speed = 0.0
        run = False
        slow_manner = False
        for k, x in enumerate(items):
            if not isinstance(x, str):
                continue
            # how a pedestrian moves is in the verb, also when the verb is part of a movement phrase
            if typ == "pedestrian" and x in RUN_VERBS:
                run = True
            if typ == "pedestrian" and x in STROLL_VERBS:
                slow_manner = True
            if used[k]:
                continue
            if x in SPEED_UP:
                speed = max(speed, 1.0)
            elif x in SLOW_DOWN_ADV:
                slow_manner = True
        # behaviours (pedestrians): free text from the behaviour verb on
        behaviors = []
        if typ == "pedestrian":
            k = 0
            while k < len(items):
                x = items[k]
                if isinstance(x, str) and x in BEHAVIOR_VERBS and not used[k]:
                    j = k + 1
                    while j < len(items) and not (isinstance(items[j], str) and items[j] in ("and", "then", "while")):
                        j += 1
                    p0 = positions[k]
                    p1 = positions[j - 1] + (items[j - 1].end - items[j - 1].start if isinstance(items[j - 1], Mention) else 1)
                    words = [t.surface for t in tokens[p0:p1]]
                    behaviors.append(_behavior_text(words))
                    for q in range(k, j):
                        used[q] = True
                    k = j
                    continue
                k += 1
        # generic motion verbs as a fallback movement
        motion = VEHICLE_MOTION if typ == "vehicle" else PEDESTRIAN_MOTION
        has_motion = any(isinstance(x, str) and x in motion and not used[k] for k, x in enumerate(items))
        if not movements and not any(self.scene.get(o).steps for o in owners):
            for k, x in enumerate(items):
                if isinstance(x, str) and x in motion and not used[k]:
                    movements.append((k, "straight" if typ == "vehicle" else "walk_sidewalk", None))
                    used[k] = True
                    break
        elif not movements and has_motion:
            found = True  # "... before reaching the crossing": the movement already said
        _check_unknown_targets(items, used, clause_text)
        targets_seen = []
        queue = any(intent == "queue" for intent, _ in placement)
        if queue and len(owners) < 2:
            raise PlanError(f"clause '{clause_text}': a queue needs two or more participants")
        for owner in owners:
            ag = self.scene.get(owner)
            # where it starts first: a movement may refer to it ("the car behind it overtakes")
            for intent, target in placement:
                tid = None
                if target is not None:
                    tids = [t for t in self.resolve(target, "object") if t != owner]
                    tid = tids[0] if tids else None
                if intent in ("lane_left", "lane_right"):
                    ag.lane = intent.split("_")[1]
                elif intent in PLACE_RELATIONS:
                    ag.place = ag.place or intent
                elif intent == "queue":
                    continue  # below, after the group's other placements
                elif ag.start_relation == "none" or tid is not None:
                    if tid is None:
                        others = [x.id for x in self.scene.agents if x.id != owner and x.id not in owners]
                        if intent in ("oncoming", "crossing", "opposite_side") and others:
                            tid = others[0]
                    if tid is not None or intent in ("oncoming", "crossing"):
                        ag.start_relation, ag.start_of = intent, tid
            k = owners.index(owner)
            if queue and k > 0:  # one behind another: "behind the bus" places the first, the rest line up
                ag.start_relation, ag.start_of = "behind", owners[k - 1]
            for _, intent, target in sorted(movements, key=lambda r: r[0]):
                if queue and intent == "static" and ag.type == "vehicle":
                    intent = "stop"  # "wait in a queue": stopped in the lane, not parked at the kerb
                tid = None
                if target is not None:
                    tids = [t for t in self.resolve(target, "object") if t != owner]
                    tid = tids[0] if tids else None
                    if target.kind == "each_other":
                        others = [o for o in owners if o != owner] or [t for t in self.last_subject if t != owner]
                        if owner != owners[0]:
                            continue  # one pair entry for "push each other"
                        tid = others[0] if others else None
                    if tid is None:
                        raise PlanError(f"cannot tell who '{target.surface}' is in clause '{clause_text}'")
                    targets_seen.append(tid)
                self._add_step(ag, intent, tid, clause_text)
                if target is not None and intent in ("overtake", "follow", "yield") and len(tids) > 1:
                    # "overtakes two cars": the rest of the group plays the part of the first
                    role = self.scene.get(tid).implied[-1:] if tid in tids else []
                    for other in tids[1:]:
                        o = self.scene.get(other)
                        if not o.steps and not o.implied:
                            o.implied.extend(role)
                found = True
            if speed > 0:
                ag.speed_factor = max(ag.speed_factor, 1.5)
                found = found or bool(movements) or bool(ag.steps)
            if slow_manner:
                ag.speed_factor = min(ag.speed_factor, 0.6)
                found = found or bool(ag.steps) or bool(movements)
            if run:
                ag.run = True
            for bh in behaviors:
                if bh not in ag.behaviors:
                    ag.behaviors.append(bh)
                found = True
        if not found and not movements and not behaviors and placement and owners:
            # "a bus is in the right lane", "there is a car behind the truck": present, not moving
            for owner in owners:
                self.scene.get(owner).implied.append(("static", None))
            found = True
        if not found and is_description:
            return False
        return found

    def _place_object(self, obj: Mention, intent: str, target: Mention | None, owners: list[str]):
        ids = [x for x in self.resolve(obj, "object") if x not in owners]
        if not ids:
            return
        ref = None
        if target is not None:
            refs = [x for x in self._resolve(target, "object") if x not in ids] if target.kind in (
                "pronoun", "pronoun_plural") else [x for x in self.resolve(target, "object") if x not in ids]
            ref = refs[0] if refs else None
        ref = ref or (owners[0] if owners else None)
        if ref is None:
            return
        for x in ids:
            ag = self.scene.get(x)
            if ag.start_relation == "none":
                ag.start_relation, ag.start_of = intent, ref

    def _add_step(self, ag: AgentDraft, intent: str, target: str | None, clause: str):
        sc = self.scene
        if intent.startswith("by:"):
            if target is None:
                raise PlanError(f"cannot tell who acts in clause '{clause}'")
            actor = sc.get(target)
            self._add_step(actor, intent[3:], ag.id, clause)
            return
        if intent == "chase":
            ag.run = True
            intent = "follow"
        if intent in ("push", "pat", "arm_around_shoulder"):
            if ag.type != "pedestrian" or (target and sc.get(target).type != "pedestrian"):
                raise PlanError(f"'{intent}' is an interaction between two pedestrians (clause '{clause}')")
            if target is None:
                group = [g for g in self._last_group() if g != ag.id]
                if not group:
                    raise PlanError(f"cannot tell whom {ag.name} interacts with in clause '{clause}'")
                target = group[0]
            if any(set(x["actors"]) == {ag.id, target} and x["type"] == intent for x in sc.interactions):
                # "two people walk arm in arm": the pair is recorded once; the other one just walks
                ag.implied.append(("walk_sidewalk", None) if intent == "arm_around_shoulder" else ("static", None))
                return
            sc.interactions.append({"type": intent, "actors": [ag.id, target]})
            ag.steps.append((intent, target, {}))
            tgt = sc.get(target)
            if intent == "arm_around_shoulder":
                tgt.implied.append(("walk_sidewalk", None))
            else:
                tgt.implied.append(("static", None))
            return
        if intent == "speed_up":
            ag.speed_change = 1
            ag.steps.append(("straight", None, {"implicit": True}))
            return
        if intent == "slow_down":
            ag.speed_change = -1
            ag.steps.append(("slow_down", None, {}))
            return
        if intent in ("pick_up", "drop_off"):
            if target is None:
                verb = "picks up" if intent == "pick_up" else "drops off"
                raise PlanError(f"cannot tell whom {ag.name} {verb} in clause '{clause}'")
            ag.steps.append(("pull_over", target, {intent: True}))
            sc.get(target).implied.append(("static", None))
            sc.notes.append(_boarding_note(ag.id, target, intent))
            return
        if intent in ("overtake", "follow") and target is None and ag.start_relation == "behind" and ag.start_of:
            target = ag.start_of  # "the car behind it overtakes": the one it starts behind
        if intent in ("overtake", "follow", "yield") and target is not None:
            tgt = sc.get(target)
            if intent == "overtake":
                if tgt.type != "vehicle":
                    ag.steps.append(("straight", None, {}))
                    return
                tgt.implied.append(("straight_slow", None))
            elif intent == "follow":
                if tgt.type != ag.type:
                    raise PlanError(f"{ag.name} cannot follow {tgt.name}: following is between two vehicles or two "
                                    f"pedestrians (clause '{clause}')")
                tgt.implied.append(("straight", None) if tgt.type == "vehicle" else ("walk_sidewalk", None))
            else:
                tgt.implied.append(("cross_road", None) if tgt.type == "pedestrian" else ("straight", None))
            ag.steps.append((intent, target, {}))
            return
        if intent == "overtake" and target is None:
            raise PlanError(f"cannot tell which vehicle {ag.name} overtakes in clause '{clause}'")
        if intent == "follow" and target is None:
            raise PlanError(f"cannot tell whom {ag.name} follows in clause '{clause}'")
        if intent == "yield":
            ag.speed_change = -1
            ag.steps.append(("slow_down", None, {}))
            return
        ag.steps.append((intent, target, {}))


TARGET_VERBS = {"overtake", "pass", "follow", "tail", "trail", "chase", "pursue", "yield", "push", "shove", "pat",
                "tap", "nudge", "tailgate", "collect", "pick"}


def _check_unknown_targets(items, used, clause: str) -> None:
    """A verb that needs another participant followed by a noun I do not know: say so, not guess."""
    for k, x in enumerate(items):
        if not (isinstance(x, str) and x in TARGET_VERBS):
            continue
        j = k + 1
        while j < len(items) and isinstance(items[j], str) and (items[j] in ADJECTIVES or items[j] in ("up", "by", "to",
                                                                                                    "moving", "past")):
            j += 1
        if j < len(items) and isinstance(items[j], str) and items[j].isalpha() and items[j] not in KNOWN_WORDS \
                and items[j] not in STOPWORDS and items[j] not in KNOWN_FORMS:
            raise PlanError(f"cannot understand '{items[j]}' in clause '{clause}': not a participant I know "
                            f"(vehicles: {', '.join(sorted(set(VEHICLE_NOUNS.values())))}; pedestrians: person, "
                            f"man, woman, child, ...)")


def _behavior_text(words: list[str]) -> str:
    words = [w for w in words if w not in (",",)]
    while words and words[0] in ("is", "are", "was", "were", "be"):
        words = words[1:]
    if words and not words[0].endswith("ing"):
        words[0] = _ing(lemma_of(words[0])[0])
    return " ".join(words).strip()[:120]


def _ing(verb: str) -> str:
    if verb.endswith("ie"):
        return verb[:-2] + "ying"
    if verb.endswith("e") and not verb.endswith("ee"):
        return verb[:-1] + "ing"
    if re.match(r"^[^aeiou]*[aeiou][bdgmnpt]$", verb):
        return verb + verb[-1] + "ing"
    return verb + "ing"


def _match_all(pattern: str, items: list, used: list[bool]):
    """All non-overlapping matches of a pattern over items (strings and Mentions), left to right."""
    toks = pattern.split()
    out = []
    i = 0
    while i < len(items):
        m = _match_at(toks, items, used, i)
        if m is not None:
            end, target = m
            out.append((i, end, target))
            for k in range(i, end):
                used[k] = True
            i = end
        else:
            i += 1
    return out


def _match_at(toks, items, used, i):
    target = None
    j = i
    for ti, tok in enumerate(toks):
        if tok == "~":
            continue
        gap = 3 if ti > 0 and toks[ti - 1] == "~" else 0
        optional = tok.startswith("?")
        alts = tok.lstrip("?").split("|")
        hit = None
        for g in range(gap + 1):
            k = j + g
            if k >= len(items) or used[k]:
                break
            it = items[k]
            if "@" in alts and isinstance(it, Mention):
                hit = k
                break
            if isinstance(it, str) and it in alts:
                hit = k
                break
            if isinstance(it, Mention) and g < gap:
                continue
            if isinstance(it, str) and it in (".", ";"):
                break
        if hit is None:
            if optional:
                continue
            return None
        if "@" in alts and isinstance(items[hit], Mention):
            target = items[hit]
        if ti == 0 and hit != i:
            return None
        j = hit + 1
    return j, target


def clean_steps(steps: list) -> list:
    """Drop steps another step already implies: 'straight' before a manoeuvre, a plain pull-over next
    to a pick-up, a stop after a pull-over, 'static' next to a movement, repeated steps."""
    kinds = [s[0] for s in steps]
    out = []
    for s in steps:
        k = s[0]
        if k == "straight" and any(x not in ("straight", "slow_down", "static") for x in kinds):
            continue
        if k == "pull_over" and s[1] is None and any(x[0] == "pull_over" and x[1] for x in steps):
            continue
        if k == "stop" and "pull_over" in kinds:
            continue
        if k == "static" and any(x not in ("static",) for x in kinds):
            continue
        if k == "walk_sidewalk" and any(x in ("arm_around_shoulder", "follow") for x in kinds):
            continue
        if k == "slow_down" and any(x == "yield" for x in kinds):
            continue
        if out and out[-1][:2] == s[:2]:
            continue
        out.append(s)
    return out


# ----------------------------------------------------------------------------- oracle answer
BASE_SPEED = {"car": 8.0, "taxi": 8.0, "truck": 6.0, "bus": 6.0, "van": 7.0, "motorcycle": 9.0, "bicycle": 4.0,
              "adult": 1.3, "child": 1.1}
MOVEMENT_RANK = {"overtake": 9, "follow": 9, "yield": 9, "u_turn": 8, "turn_left": 7, "turn_right": 7,
                 "lane_change_left": 6, "lane_change_right": 6, "lane_change": 6, "pull_over": 5, "stop": 4, "cross_road": 7,
                 "walk_sidewalk": 3, "push": 8, "pat": 8, "arm_around_shoulder": 8, "slow_down": 2, "straight": 1,
                 "static": 0}
PHRASES = {
    "straight": "Drive straight on.", "turn_left": "Turn left at the next junction.",
    "turn_right": "Turn right at the next junction.", "u_turn": "Make a U-turn.",
    "lane_change_left": "Change to the left lane.", "lane_change_right": "Change to the right lane.",
    "lane_change": "Change lanes.",
    "pull_over": "Pull over to the kerb.", "stop": "Come to a stop in your lane.",
    "slow_down": "Slow down.", "static_vehicle": "Stay parked.", "static_pedestrian": "Stand still.",
    "walk_sidewalk": "Walk along the sidewalk.", "cross_road": "Cross the road.",
}


def draft_to_oracle(scene: SceneDraft, instruction: str) -> dict:
    """Turn the parsed scene into the oracle answer (movement, speed, guide, start, schedule)."""
    agents_out = []
    deps: dict[str, set[str]] = {}
    _untangle(scene)
    _imply_from_placements(scene)
    behind_last: dict[str, str] = {}  # who was last placed behind an agent
    for ag in scene.agents:
        steps = clean_steps(ag.steps)
        if not steps and not ag.implied and ag.behaviors and ag.type == "pedestrian":
            ag.implied.append(("static", None))
        if not steps:
            if not ag.implied:
                raise PlanError(f"'{ag.name}' is mentioned but I cannot tell what it does in '{instruction}'. "
                                f"I understand {SUPPORTED_SUMMARY}")
            # Its role as someone else's object decides (the overtaken car drives on, slower).
            intent = ag.implied[0][0]
            if intent == "straight_slow":
                ag.speed_factor = min(ag.speed_factor, 0.35)
                intent = "straight"
            steps = [(intent, None, {"implied": True})]
            scene.notes.append(f"{ag.id} ({ag.name}): no movement given, planned as {intent.replace('_', ' ')} "
                               f"from its role in the scene")
        elif any(i[0] == "straight_slow" for i in ag.implied):
            ag.speed_factor = min(ag.speed_factor, 0.35)
        # interactive step first decides the movement label
        main = max(steps, key=lambda s: MOVEMENT_RANK.get(s[0], 0))[0]
        if main in ("push", "pat"):
            movement = "walk_sidewalk"
        elif main == "arm_around_shoulder":
            movement = "walk_sidewalk"
        elif main == "slow_down":
            movement = "yield"
        else:
            movement = main
        if ag.type == "pedestrian" and movement not in ("static", "walk_sidewalk", "cross_road", "follow"):
            raise PlanError(f"{ag.id} ({ag.name}) is a pedestrian and cannot '{movement.replace('_', ' ')}'")
        if ag.type == "vehicle" and movement in ("walk_sidewalk", "cross_road"):
            raise PlanError(f"{ag.id} ({ag.name}) is a vehicle and cannot '{movement.replace('_', ' ')}'")
        base = BASE_SPEED.get(ag.category, 8.0 if ag.type == "vehicle" else 1.3)
        speed = base * ag.speed_factor
        if ag.type == "pedestrian" and ag.run:
            speed = 3.0 * ag.speed_factor if ag.speed_factor < 1 else 3.0
        if movement == "static":
            speed = 0.0
        targets = [s[1] for s in steps if s[1]]
        for s in steps:
            if s[0] == "overtake" and s[1]:
                speed = max(speed, 10.0)
        guide = _guide(ag, steps, movement, speed)
        rel, of = ag.start_relation, ag.start_of
        if rel != "none" and of is None:
            rel = "none" if rel not in ("oncoming", "crossing") else rel
        if of is not None and of == ag.id:
            rel, of = "none", None
        if any(s[0] in ("overtake", "follow") and s[1] for s in steps) and rel == "none":
            rel, of = "behind", next(s[1] for s in steps if s[0] in ("overtake", "follow") and s[1])
        if any(s[0] in ("push", "pat") for s in steps) and rel == "none":
            rel, of = "near", next(s[1] for s in steps if s[0] in ("push", "pat"))
        if any(s[0] == "arm_around_shoulder" for s in steps):
            rel, of = "beside", next(s[1] for s in steps if s[0] == "arm_around_shoulder")
        if rel in ("oncoming", "crossing") and of is None:
            others = [a.id for a in scene.agents if a.id != ag.id and a.type == "vehicle"]
            of = others[0] if others else None
            if of is None:
                rel = "none"
        # "a car waits at the junction" (static), "... waits at the traffic light, then turns left" (a
        # wait before the movement: it starts there, at rest)
        waits_first = bool(ag.steps) and ag.steps[0][0] == "static" and movement != "static"
        if rel == "none" and ag.place and (movement == "static" or waits_first):
            rel = ag.place
        if rel == "behind" and of is not None:  # "two cars follow a bus": in line, not on one spot
            chained = behind_last.get(of)
            behind_last[of] = ag.id
            if chained is not None and chained != ag.id:
                if any(st[0] == "follow" and st[1] == of for st in steps):  # and each follows the one ahead
                    steps = [(st[0], chained, *st[2:]) if st[0] == "follow" and st[1] == of else st for st in steps]
                    targets = [st[1] for st in steps if st[1]]
                    guide = _guide(ag, steps, movement, speed)
                of = chained
        deps[ag.id] = set(targets) | ({of} if of else set())
        agents_out.append({
            "id": ag.id, "name": ag.name, "type": ag.type, "category": ag.category, "movement": movement,
            "speed": round(float(speed), 2), "guide": guide,
            "start": {"relation": rel, "of": of, "lane": ag.lane},
        })
    schedule = _schedule(deps, [a["id"] for a in agents_out])
    return {"agents": agents_out, "interactions": scene.interactions, "schedule": schedule}


SYMMETRIC_RELATIONS = ("oncoming", "crossing", "beside", "near", "opposite_side")


def _boarding_note(vehicle: str, passenger: str, intent: str) -> str:
    """What a pick-up or drop-off plans (the stop) and what it does not (getting in or out)."""
    if intent == "drop_off":
        return (f"{vehicle} drops off {passenger}: planned as a stop at the kerb beside {passenger}, who stands there "
                f"from the start (getting out of the vehicle is not simulated)")
    return (f"{vehicle} picks up {passenger}: planned as a stop at the kerb beside {passenger}, who waits there "
            f"(getting in is not simulated)")


def _untangle(scene: SceneDraft) -> None:
    """An agent placed relative to one that depends on it would make a cycle: move the (symmetric)
    placement to the dependent agent. A pull-over next to a pedestrian is a pick-up of them."""
    for ag in scene.agents:
        if ag.start_of and ag.start_relation in ("beside", "near") and any(s[0] == "pull_over" and s[1] is None
                                                                         for s in ag.steps):
            tgt = scene.get(ag.start_of)
            if tgt.type == "pedestrian":
                ag.steps = [(("pull_over", tgt.id, {"pick_up": True}) if s[0] == "pull_over" else s) for s in ag.steps]
                ag.start_relation, ag.start_of = "none", None
                scene.notes.append(_boarding_note(ag.id, tgt.id, "pick_up"))
                if not tgt.steps:
                    tgt.implied.append(("static", None))
    for ag in scene.agents:
        if ag.start_relation in ("oncoming", "crossing") and ag.start_of is None:
            others = [a.id for a in scene.agents if a.id != ag.id and a.type == "vehicle"]
            ag.start_of = others[0] if others else None
            if ag.start_of is None:
                ag.start_relation = "none"
    # Mutual placements ("a car ... an oncoming truck" places each oncoming of the other): one of
    # them says it all, and both would make each agent wait for the other. The later-mentioned agent
    # keeps its placement; placements that contradict each other make an impossible instruction.
    for ag in scene.agents:
        other = scene.get(ag.start_of) if ag.start_of else None
        if other is None or other.start_of != ag.id:
            continue
        if ag.start_relation == {"ahead": "behind", "behind": "ahead"}.get(other.start_relation, other.start_relation):
            ag.start_relation, ag.start_of = "none", None  # `ag` comes first in mention order
        elif {ag.start_relation, other.start_relation} & {"oncoming", "crossing"} and \
                not {ag.start_relation, other.start_relation} <= {"oncoming", "crossing"}:
            # "a car turns left in front of an oncoming truck": the direction the other comes from
            # says more than "in front of" (across its path); keep that one
            keep_other = other.start_relation in ("oncoming", "crossing")
            drop = ag if keep_other else other
            drop.start_relation, drop.start_of = "none", None
        else:
            raise PlanError(f"{ag.id} ({ag.name}) starts {ag.start_relation.replace('_', ' ')} {other.id} and "
                            f"{other.id} ({other.name}) starts {other.start_relation.replace('_', ' ')} {ag.id}: "
                            "the two placements contradict each other")
    targets = {a.id: {s[1] for s in a.steps if s[1]} for a in scene.agents}
    for ag in scene.agents:
        of = ag.start_of
        if of and ag.id in targets.get(of, set()):
            other = scene.get(of)
            inverse = {"ahead": "behind", "behind": "ahead"}.get(ag.start_relation, ag.start_relation)
            if (ag.start_relation in SYMMETRIC_RELATIONS + ("ahead", "behind") and other.start_relation == "none") \
                    or other.start_of == ag.id:
                other.start_relation, other.start_of = inverse, ag.id
            ag.start_relation, ag.start_of = "none", None


def _imply_from_placements(scene: SceneDraft) -> None:
    """An agent named only as where another one starts ("a car drives next to a truck", "a man stands
    next to a car") does what fits that role: a vehicle beside, behind, ahead of, oncoming or crossing a
    moving vehicle drives on, a pedestrian beside / near / behind / ahead of a walking one walks along,
    a vehicle someone crosses in front of drives on, anything else stands still (a vehicle: parked). A
    vehicle only said to be oncoming or coming from a side drives on."""
    for ag in scene.agents:
        if ag.steps or ag.implied:
            continue
        if ag.type == "vehicle" and ag.start_relation in ("oncoming", "crossing"):
            ag.implied.append(("straight", None))  # "an oncoming truck", "a car from the left": it drives
            continue
        placer = next((o for o in scene.agents if o.start_of == ag.id), None)
        if placer is None:
            continue
        moves = {s[0] for s in placer.steps} | {i[0] for i in placer.implied}
        moving = bool(moves - {"static", "stop"})
        if moving and ag.type == placer.type == "vehicle" and \
                placer.start_relation in ("beside", "behind", "ahead", "oncoming", "crossing"):
            ag.implied.append(("straight", None))
        elif ag.type == "vehicle" and placer.type == "pedestrian" and "cross_road" in moves and \
                placer.start_relation == "ahead":
            # "a child runs across the road in front of a car": the car drives; the planner's
            # collision re-timing makes it wait for the child
            ag.implied.append(("straight", None))
        elif moving and ag.type == placer.type == "pedestrian" and "walk_sidewalk" in moves and \
                placer.start_relation in ("beside", "near", "behind", "ahead"):
            ag.implied.append(("walk_sidewalk", None))
        else:
            ag.implied.append(("static", None))


def _guide(ag: AgentDraft, steps, movement: str, speed: float) -> str:
    parts = [f"You are {ag.id}, {ag.name}."]
    seq = []
    for intent, target, extra in steps:
        if intent == "straight" and extra.get("implicit") and len(steps) > 1:
            continue
        if intent == "overtake":
            seq.append(f"Overtake {target}: start behind it in its lane and end in front of it.")
        elif intent == "follow":
            verb = "Chase" if ag.type == "pedestrian" and ag.run else "Follow"
            seq.append(f"{verb} {target}.")
        elif intent == "yield":
            seq.append(f"Yield to {target}.")
        elif intent == "pull_over" and target:
            seq.append(f"Let {target} out at the kerb." if extra.get("drop_off") else f"Pick up {target} at the kerb.")
        elif intent == "push":
            seq.append(f"Push {target}.")
        elif intent == "pat":
            seq.append(f"Pat {target} on the shoulder.")
        elif intent == "arm_around_shoulder":
            seq.append(f"Walk with your arm around {target}'s shoulder.")
        elif intent == "static":
            seq.append(PHRASES["static_" + ag.type])
        elif intent == "walk_sidewalk" and ag.type == "pedestrian" and ag.run:
            seq.append("Run along the sidewalk.")
        elif intent == "cross_road" and ag.run:
            seq.append("Run across the road.")
        elif intent in PHRASES:
            seq.append(PHRASES[intent])
        else:
            raise PlanError(f"{ag.id}: internal: no guide phrase for {intent}")
    if len(seq) > 1:
        seq = [seq[0]] + ["Then " + s[0].lower() + s[1:] for s in seq[1:]]
    parts += seq
    if ag.speed_change > 0:
        parts.append("Speed up.")
    if ag.behaviors:
        parts.append("Meanwhile you are " + " and ".join(ag.behaviors) + ".")
    verb = "Drive" if ag.type == "vehicle" else "Walk"
    if ag.speed_factor > 1.2 and movement not in ("static",) and not ag.run:
        parts.append(f"{verb} quickly.")
    elif ag.speed_factor < 0.8 and movement not in ("static",):
        parts.append(f"{verb} slowly.")
    return " ".join(parts)


def _schedule(deps: dict[str, set[str]], order: list[str]) -> list[list[str]]:
    level: dict[str, int] = {}
    visiting: set[str] = set()

    def depth(a):
        if a in level:
            return level[a]
        if a in visiting:
            raise PlanError(f"circular dependency between agents involving {a}: each waits for the other")
        visiting.add(a)
        d = 0
        for b in deps.get(a, ()):
            if b in deps:
                d = max(d, depth(b) + 1)
        visiting.discard(a)
        level[a] = d
        return d

    for a in order:
        depth(a)
    stages: list[list[str]] = [[] for _ in range(max(level.values(), default=0) + 1)]
    for a in order:
        stages[level[a]].append(a)
    return [s for s in stages if s]


def oracle_answer(instruction: str) -> tuple[dict, list[str]]:
    """Offline oracle: (answer, notes)."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise PlanError("empty instruction: say who does what, e.g. 'a car turns left at the intersection'")
    u = Understanding(instruction)
    scene = u.parse()
    if not scene.agents:
        raise PlanError(f"no participant found in '{instruction}'. I understand {SUPPORTED_SUMMARY}")
    if len(scene.agents) > 16:
        raise PlanError(f"too many participants ({len(scene.agents)}); at most 16 per scene")
    return draft_to_oracle(scene, instruction), scene.notes


# ------------------------------------------------------------------------------ actor answer
DEFAULT_GAP = {"vehicle": 12.0, "pedestrian": 2.0}


def actor_answer(record: dict, guide: str, planned: dict[str, dict]) -> dict:
    """Offline actor: read the guide (and the agent record the oracle gave) into keypoints.

    `planned` maps ids of agents already planned to their records (type, movement)."""
    aid, typ = record["id"], record["type"]
    u = Understanding(guide, actor_mode=True, self_id=aid, self_type=typ, known_ids=set(planned) | {aid})
    for pid, prec in planned.items():
        u.id_types[pid] = prec.get("type", "vehicle")
    # "You are car_0, a red car." introduces the agent: skip it.
    body = re.sub(r"^\s*you are [a-z]+_\d+\b[^.]*\.", "", guide.strip(), flags=re.IGNORECASE)
    u.text = "you " + body.strip() if body.strip() and not body.strip().lower().startswith("you") else body
    if not body.strip():
        steps = []
        scene = SceneDraft()
    else:
        u.text = body
        # Guides are imperatives: give every sentence the subject 'you'.
        sentences = [s.strip() for s in re.split(r"(?<=[.!?])\s+", body) if s.strip()]
        u.text = " ".join(_imperative_to_you(s) for s in sentences)
        scene = u.parse()
        me = scene.get(aid)
        steps = clean_steps(me.steps)
    me = scene.get(aid) if steps or body.strip() else AgentDraft(aid, typ, "", "", aid)
    movement = record.get("movement", "static")
    if not steps:
        steps = [(movement if movement != "yield" else "slow_down", None, {})] if movement != "static" else []
    depend: list = [None, "none"]
    kps: list[dict] = []
    speed_change = me.speed_change
    behavior = " and ".join(me.behaviors)
    start = record.get("start") or {}
    for k_step, (intent, target, extra) in enumerate(steps):
        last = k_step == len(steps) - 1
        if target is not None and target not in planned:
            raise PlanError(f"{aid}: guide names {target}, which is not planned before it")
        if typ == "vehicle":
            if intent == "straight":
                kps.append(_k0("front", "centerline", "straight", 60))
            elif intent in ("turn_left", "turn_right"):
                kps.append(_k0("front", "centerline", intent.split("_")[1], 30))
            elif intent == "u_turn":
                kps += [_k0("front", "centerline", "straight", 4), {"type": 1, "relation": "opposite_direction_adjacent",
                                                                    "distance": 30}]
            elif intent in ("lane_change_left", "lane_change_right", "lane_change"):
                side = intent.split("_")[2] if intent != "lane_change" else "either"
                kps.append({"type": 1, "relation": "same_direction_adjacent", "side": side,
                            "distance": 25 if last else 15})
                if last:
                    kps.append(_k0("front", "centerline", "straight", 30))
            elif intent == "pull_over":
                if target:
                    depend = [target, "start"]
                    kps.append({"type": 2, "point": "start", "ahead": 0.0, "lateral": 0.0, "line": "boundary",
                                "stop": True})
                    speed_change = min(speed_change, 0)
                else:
                    kps.append({**_k0("front", "boundary", "straight", 30), "stop": True})
            elif intent == "stop":
                kps.append({**_k0("front", "centerline", "straight", 22), "stop": True})
            elif intent == "slow_down":
                speed_change = -1
                if not any(s[0] not in ("slow_down",) for s in steps):
                    kps.append(_k0("front", "centerline", "straight", 60))
            elif intent == "overtake":
                depend = [target, "trajectory"]
                kps += [_k0("left", "centerline", "straight", 14), {"type": 2, "point": "end",
                                                                    "ahead": 14.0 if last else 10.0, "lateral": 0.0}]
                if last:
                    kps.append(_k0("front", "centerline", "straight", 25))
            elif intent == "follow":
                depend = [target, "trajectory"]
                kps.append({"type": 2, "point": "trajectory", "ahead": -DEFAULT_GAP["vehicle"], "lateral": 0.0})
            elif intent == "yield":
                depend = [target, "trajectory"]
                speed_change = -1
                if not any(s[0] in ("turn_left", "turn_right", "straight", "u_turn") for s in steps):
                    kps.append(_k0("front", "centerline", "straight", 60))
            elif intent == "static":
                kps = []
            else:
                raise PlanError(f"{aid}: a vehicle cannot '{intent.replace('_', ' ')}'")
        else:
            if intent == "walk_sidewalk":
                kps.append(_k0("front", "centerline", "straight", 30 if last else 4))
            elif intent == "cross_road":
                kps.append({"type": 1, "relation": "opposite_boundary", "distance": 2.0})
            elif intent == "follow":
                depend = [target, "trajectory"]
                kps.append({"type": 2, "point": "trajectory", "ahead": -DEFAULT_GAP["pedestrian"] * (2 if me.run else 1),
                            "lateral": 0.0})
                if me.run or "chase" in guide.lower():
                    speed_change = 1
            elif intent in ("push", "pat"):
                depend = [target, "end"]
                kps.append({"type": 2, "point": "end", "ahead": -0.7, "lateral": 0.0, "stop": True})
                behavior = behavior or ("pushing " if intent == "push" else "patting ") + target
            elif intent == "arm_around_shoulder":
                depend = [target, "trajectory"]
                kps = [{"type": 2, "point": "trajectory", "ahead": 0.0, "lateral": 0.55}]
                behavior = behavior or f"arm around {target}'s shoulder"
            elif intent == "static":
                kps = []
            else:
                raise PlanError(f"{aid}: a pedestrian cannot '{intent.replace('_', ' ')}'")
    walker = planned.get(start.get("of")) or {}
    if typ == "pedestrian" and start.get("relation") == "beside" and [s[0] for s in steps] == ["walk_sidewalk"] \
            and walker.get("type") == "pedestrian" and walker.get("movement") == "walk_sidewalk":
        # "a man walks beside a woman": at her side all the way, not two walks that part at once
        depend = [start["of"], "trajectory"]
        kps = [{"type": 2, "point": "trajectory", "ahead": 0.0, "lateral": 0.7}]
    shadow = [k for k in kps if k.get("type") == 2 and k.get("point") == "trajectory"]
    if shadow and len(kps) > 1:
        kps = shadow[:1]  # following / walking with someone: their path is the whole plan
    if depend[0] is None and start.get("of") and start.get("relation", "none") != "none":
        depend = [start["of"], "start"]
    if typ == "pedestrian" and me.speed_factor > 1.2 and speed_change == 0 and movement == "follow":
        speed_change = 1
    return {"depend": depend, "speed_change": int(speed_change), "keypoints": kps[:8], "behavior": behavior[:200]}


def _imperative_to_you(sentence: str) -> str:
    s = sentence.strip()
    low = s.lower()
    if low.startswith(("you ", "then you ", "meanwhile you ")):
        return s
    if low.startswith("then "):
        return "Then you " + s[5:]
    return "You " + s[0].lower() + s[1:]


def _k0(position, line, direction, distance):
    return {"type": 0, "position": position, "line": line, "direction": direction, "distance": float(distance)}


# ---------------------------------------------------------------------------------- the stand-in
class OfflineLLM:
    """Answers the oracle and actor questions deterministically, with the LLM client's interface."""

    configured = True

    def __init__(self):
        self.calls = 0
        self.notes: dict[str, list[str]] = {}  # instruction -> interpretations it had to make

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        return None

    async def complete_json(self, messages: list[dict], schema: dict, validate=None, name: str = "answer") -> Any:
        from .llm import validate_schema

        self.calls += 1
        user = messages[-1]["content"]
        if name == "oracle":
            instruction = _field(user, "Instruction")
            answer, notes = oracle_answer(instruction)
            answer = dict(answer)
            self.notes[instruction] = notes
        elif name.startswith("actor"):
            record = orjson.loads(_field(user, "Your record"))
            planned = orjson.loads(_field(user, "Planned before you"))
            guide = _field(user, "Your guide")
            answer = actor_answer(record, guide, planned)
        else:
            raise PlanError(f"offline planner: unknown question {name!r}")
        try:
            validate_schema(answer, schema)
            if validate is not None:
                validate(answer)
        except ValueError as e:
            raise PlanError(f"offline planner produced an invalid {name} answer ({e}); this is a bug") from e
        return answer


def _field(text: str, label: str) -> str:
    m = re.search(rf"^{re.escape(label)}:\s*(.*)$", text, flags=re.MULTILINE)
    if not m:
        raise PlanError(f"offline planner: message has no '{label}:' line")
    return m.group(1).strip()
