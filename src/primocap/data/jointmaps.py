"""Joint-name maps from source skeletons to primocap's semantic joint labels.

A map sends a *source* joint name to a semantic label (``pelvis``, ``spine_low``,
``spine_mid``, ``chest``, ``neck``, ``neck_upper``, ``head``, ``l_collar``, ``l_upperarm``,
``l_forearm``, ``l_hand``, ``l_hipjoint``, ``l_thigh``, ``l_shin``, ``l_foot``, ``l_toe`` and
the ``r_`` twins). Each body model labels its own joints the same way
(:attr:`primocap.body.base.BodyModel.semantic`), so a source joint drives the target joint
with the same label.

Built-in maps cover the skeletons we meet most; :func:`auto_map` matches any other skeleton
from name synonyms checked against the hierarchy, and :func:`load_map_file` reads a user map
(JSON ``{"source joint": "semantic label or target joint name", ...}``).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from primocap.errors import PrimocapError

SIDES = ("l", "r")
LIMB_LABELS = ["collar", "upperarm", "forearm", "hand", "hipjoint", "thigh", "shin", "foot", "toe"]
SEMANTIC_LABELS = ["pelvis", "spine_low", "spine_mid", "chest", "neck", "neck_upper", "head"] + [
    f"{s}_{p}" for s in SIDES for p in LIMB_LABELS
]
#: labels a skeleton must provide for retargeting to be meaningful
REQUIRED = ["pelvis", "head"] + [f"{s}_{p}" for s in SIDES for p in ("upperarm", "forearm", "thigh", "shin", "foot")]


def _sided(prefix_l: str, prefix_r: str, names: dict[str, str], suffix: bool = False) -> dict[str, str]:
    out = {}
    for part, label in names.items():
        for side, pre in (("l", prefix_l), ("r", prefix_r)):
            out[f"{part}{pre}" if suffix else f"{pre}{part}"] = f"{side}_{label}"
    return out


BUILTIN_MAPS: dict[str, dict[str, str]] = {
    # CMU conversions with MotionBuilder names (cgspeed; Anny's cmu_mb rig uses the same names)
    "cmu": {
        "Hips": "pelvis",
        "LowerBack": "spine_low",
        "Spine": "spine_mid",
        "Spine1": "chest",
        "Neck": "neck",
        "Neck1": "neck_upper",
        "Head": "head",
        "LHipJoint": "l_hipjoint",
        "RHipJoint": "r_hipjoint",
        **_sided(
            "Left",
            "Right",
            {
                "UpLeg": "thigh",
                "Leg": "shin",
                "Foot": "foot",
                "ToeBase": "toe",
                "Shoulder": "collar",
                "Arm": "upperarm",
                "ForeArm": "forearm",
                "Hand": "hand",
            },
        ),
    },
    # CMU "daz-friendly" conversions
    "cmu-daz": {
        "hip": "pelvis",
        "abdomen": "spine_low",
        "chest": "chest",
        "neck": "neck",
        "head": "head",
        **_sided(
            "l",
            "r",
            {
                "Buttock": "hipjoint",
                "Thigh": "thigh",
                "Shin": "shin",
                "Foot": "foot",
                "Toe": "toe",
                "Collar": "collar",
                "Shldr": "upperarm",
                "ForeArm": "forearm",
                "Hand": "hand",
            },
        ),
    },
    # Bandai Namco Research Motion Dataset 1 and 2
    "bandai": {
        "Hips": "pelvis",
        "Spine": "spine_low",
        "Chest": "chest",
        "Neck": "neck",
        "Head": "head",
        **_sided(
            "_L",
            "_R",
            {
                "Shoulder": "collar",
                "UpperArm": "upperarm",
                "LowerArm": "forearm",
                "Hand": "hand",
                "UpperLeg": "thigh",
                "LowerLeg": "shin",
                "Foot": "foot",
                "Toes": "toe",
            },
            suffix=True,
        ),
    },
    # "Boxing_Toes"-style naming (assimp test models and similar exports)
    "boxing": {
        "Hips": "pelvis",
        "Ab": "spine_low",
        "Chest": "chest",
        "Neck": "neck",
        "Head": "head",
        **_sided(
            "Left",
            "Right",
            {
                "Collar": "collar",
                "Shoulder": "upperarm",
                "Elbow": "forearm",
                "Wrist": "hand",
                "Hip": "thigh",
                "Knee": "shin",
                "Ankle": "foot",
                "Toes": "toe",
            },
        ),
    },
    # Mixamo (names carry a "mixamorig:" namespace, stripped before matching)
    "mixamo": {
        "Hips": "pelvis",
        "Spine": "spine_low",
        "Spine1": "spine_mid",
        "Spine2": "chest",
        "Neck": "neck",
        "Head": "head",
        **_sided(
            "Left",
            "Right",
            {
                "Shoulder": "collar",
                "Arm": "upperarm",
                "ForeArm": "forearm",
                "Hand": "hand",
                "UpLeg": "thigh",
                "Leg": "shin",
                "Foot": "foot",
                "ToeBase": "toe",
            },
        ),
    },
}


def strip_namespace(name: str) -> str:
    """``"mixamorig:LeftArm"`` -> ``"LeftArm"``; ``"Armature|Hips"`` -> ``"Hips"``."""
    return re.split(r"[:|]", name)[-1].strip()


def apply_builtin_map(names: list[str], map_name: str) -> dict[str, str]:
    """Source joint name -> semantic label for the names present in ``names``."""
    table = BUILTIN_MAPS[map_name]
    out = {}
    for n in names:
        key = strip_namespace(n)
        if key in table:
            out[n] = table[key]
    return out


def missing_required(mapping: dict[str, str]) -> list[str]:
    have = set(mapping.values())
    return [r for r in REQUIRED if r not in have]


def choose_builtin_map(names: list[str]) -> tuple[str | None, dict[str, str]]:
    """The built-in map that covers every required label with the most joints, or (None, {})."""
    best, best_map = None, {}
    for map_name in BUILTIN_MAPS:
        m = apply_builtin_map(names, map_name)
        if not missing_required(m) and len(m) > len(best_map):
            best, best_map = map_name, m
    return best, best_map


def load_map_file(path: str | Path, names: list[str], target_semantic: dict[str, str] | None = None) -> dict[str, str]:
    """Read a user map (JSON object: source joint -> semantic label or target joint name)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise PrimocapError("joint map file not found", path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PrimocapError(f"joint map is not valid JSON ({e})", path) from None
    if not isinstance(raw, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in raw.items()):
        raise PrimocapError('joint map must be a JSON object {"source joint": "label", ...}', path)
    target_semantic = target_semantic or {}
    out = {}
    for src, dst in raw.items():
        if src not in names:
            raise PrimocapError(f"joint map names source joint {src!r}, which the skeleton lacks", path)
        label = target_semantic.get(dst, dst)
        if label not in SEMANTIC_LABELS:
            raise PrimocapError(
                f"joint map target {dst!r} is neither a semantic label ({', '.join(SEMANTIC_LABELS)}) "
                "nor a joint of the body model",
                path,
            )
        out[src] = label
    return out


# -- automatic matching ---------------------------------------------------------------------

_PART_WORDS = (
    "femur|tibia|humerus|radius|ulna|clavicle|collar|shoulder|shldr|thigh|shin|knee|ankle|foot|toe|toes|"
    "hand|wrist|elbow|arm|forearm|upperarm|leg|upleg|upperleg|lowerleg|hip|hipjoint|buttock|thumb|finger|"
    "fingers|index|middle|ring|pinky|eye|calf|heel|ball|handthumb|hand"
)


def side_of(name: str) -> str | None:
    """'l', 'r' or None from a joint name: Left/Right words, L_/_L/.L markers, CMU ASF ``lfemur``."""
    raw = strip_namespace(name)
    n = raw.lower()
    if re.search(r"(^|[^a-z])left|^left|left$", n) or n.startswith("left"):
        return "l"
    if re.search(r"(^|[^a-z])right|^right|right$", n) or n.startswith("right"):
        return "r"
    for side in SIDES:
        if re.search(rf"(^|[_\.\s\-]){side}([_\.\s\-]|$)", n):
            return side
        if re.match(rf"^{side.upper()}[A-Z_]", raw) or re.match(rf"^{side}[A-Z]", raw):
            return side
        if re.match(rf"^{side}({_PART_WORDS})", n):
            return side
    return None


def auto_map(names: list[str], parents: list[int], offsets: np.ndarray) -> tuple[dict[str, str], list[str]]:
    """Match a skeleton to semantic labels from its hierarchy, bone lengths and side markers.

    Structure first, names second: the pelvis is the shallowest joint with three or more
    children including a left and a right one; the chest is the joint of the spine with a left
    and a right child branch; on each leg and arm chain the two longest consecutive bones are
    thigh/shin and upper arm/forearm, followed by foot/toe and hand, preceded by the hip joint or
    collar. Names only decide sides (Left/Right, L_/_R, lfemur...).

    Returns:
        (mapping source name -> label, log lines describing what was matched).
    Raises:
        PrimocapError listing the required labels that could not be matched.
    """
    J = len(names)
    children = [[] for _ in range(J)]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    side = [side_of(n) for n in names]
    lengths = np.linalg.norm(np.asarray(offsets, dtype=np.float64), axis=-1)

    def subtree(j):
        out, stack = [], [j]
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(children[k])
        return out

    def height(j):
        return 1 + max((height(c) for c in children[j]), default=0)

    def has_sides(j):
        kinds = {side[k] for c in children[j] for k in subtree(c)[:1]}
        return "l" in kinds and "r" in kinds

    mapping: dict[str, str] = {}
    log: list[str] = []
    order = sorted(range(J), key=lambda j: _depth(parents, j))
    pelvis = next((j for j in order if len(children[j]) >= 3 and has_sides(j)), None)
    if pelvis is None:
        pelvis = next((j for j in order if len(children[j]) >= 2 and has_sides(j)), None)
    if pelvis is not None:
        mapping[names[pelvis]] = "pelvis"
        spine_children = [c for c in children[pelvis] if side[c] is None]
        # chest: first joint down the unsided branch with sided children on both sides
        chain, chest = [], None
        j = max(spine_children, key=height) if spine_children else None
        while j is not None:
            chain.append(j)
            if has_sides(j):
                chest = j
                break
            unsided = [c for c in children[j] if side[c] is None]
            j = max(unsided, key=height) if unsided else None
        if chest is not None:
            labels = {1: ["chest"], 2: ["spine_low", "chest"], 3: ["spine_low", "spine_mid", "chest"]}
            n = len(chain)
            picks = labels.get(n) or ["spine_low", "spine_mid", "chest"]
            idx = {1: [0], 2: [0, 1], 3: [0, 1, 2]}.get(n) or [0, n // 2, n - 1]
            for k, lab in zip(idx, picks):
                mapping[names[chain[k]]] = lab
            # neck and head: unsided chain above the chest
            up = [c for c in children[chest] if side[c] is None]
            neck_chain = []
            j = max(up, key=height) if up else None
            while j is not None:
                neck_chain.append(j)
                nxt = [c for c in children[j] if side[c] is None]
                j = max(nxt, key=height) if nxt else None
            if neck_chain:
                mapping[names[neck_chain[-1]]] = "head"
                if len(neck_chain) >= 2:
                    mapping[names[neck_chain[0]]] = "neck"
                if len(neck_chain) >= 3:
                    mapping[names[neck_chain[1]]] = "neck_upper"
            for c in children[chest]:
                if side[c] is not None:
                    _match_limb(c, side[c], "arm", children, lengths, height, names, mapping)
        for c in children[pelvis]:
            if side[c] is not None:
                _match_limb(c, side[c], "leg", children, lengths, height, names, mapping)
    missing = missing_required(mapping)
    if missing:
        raise PrimocapError(
            "cannot match the skeleton automatically: no joint found for "
            + ", ".join(missing)
            + f"; joints in the file: {', '.join(names)}; built-in maps tried: {', '.join(BUILTIN_MAPS)}",
            hint="write a JSON joint map and pass --joint-map FILE",
        )
    for src, lab in mapping.items():
        log.append(f"{src} -> {lab}")
    return mapping, log


def _depth(parents, j):
    d = 0
    while parents[j] >= 0:
        j, d = parents[j], d + 1
    return d


def _match_limb(start, side, kind, children, lengths, height, names, mapping):
    chain, j = [], start
    while j is not None:
        chain.append(j)
        j = max(children[j], key=height) if children[j] else None
    # bone k goes from chain[k] to chain[k+1]; its length is the child's offset length
    bone = [lengths[chain[k + 1]] for k in range(len(chain) - 1)]
    if len(bone) < 2:
        return
    k = int(np.argmax([bone[i] + bone[i + 1] for i in range(len(bone) - 1)]))
    if kind == "leg":
        labels = {k - 1: "hipjoint", k: "thigh", k + 1: "shin", k + 2: "foot", k + 3: "toe"}
    else:
        labels = {k - 1: "collar", k: "upperarm", k + 1: "forearm", k + 2: "hand"}
    for i, lab in labels.items():
        if 0 <= i < len(chain):
            mapping[names[chain[i]]] = f"{side}_{lab}"
