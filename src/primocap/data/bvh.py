"""A robust reader for BVH (Biovision Hierarchy) motion files.

A BVH file has two parts::

    HIERARCHY
    ROOT Hips
    {
        OFFSET 0 0 0
        CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
        JOINT Spine
        {
            OFFSET 0 10 0
            CHANNELS 3 Zrotation Xrotation Yrotation
            End Site
            {
                OFFSET 0 5 0
            }
        }
    }
    MOTION
    Frames: 2
    Frame Time: 0.0083333
    <one line of C numbers per frame>

Conventions used here (and by the rest of primocap):

- Joints are kept in file order, ROOT first, so ``parents[j] < j``. End Sites are not joints;
  their offsets are kept in :attr:`Bvh.end_sites`, keyed by the joint that holds them.
- A joint's local rotation is the product of its rotation channels *in the order they are
  listed* (intrinsic Euler angles in degrees): ``Zrotation Xrotation Yrotation`` with values
  ``(a, b, c)`` is ``Rz(a) @ Rx(b) @ Ry(c)``. Any subset and order of the three axes is allowed.
- A joint's local translation is its OFFSET, except that each axis that has a position channel
  takes the channel's value instead. For the usual root with ``Xposition Yposition Zposition``
  (and OFFSET 0) this is the root position; files such as the Bandai Namco dataset give every
  joint 6 channels whose position values replace the offset.
- Forward kinematics: ``G_j = G_parent @ R_j`` and ``p_j = p_parent + G_parent @ t_j``, in file
  units (centimetres, inches... whatever the file uses; nothing is rescaled).

Parsing is linear-time and never raises anything but :class:`~primocap.errors.PrimocapError`
for bad input; every message names the file and the 1-based line number of the problem.
Keywords are case-insensitive, any whitespace (tabs, CRLF, blank lines) is accepted, and joint
names may contain any non-blank characters (``mixamorig:Hips``, ``Bip01.L``...). Only one ROOT
per file is supported. The MOTION block is converted with a single numpy call, after a cheap
per-line count check.
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from primocap.errors import PrimocapError
from primocap.geometry.rotations import euler_to_rotmat, rotation_angle

__all__ = ["Bvh", "read_bvh", "parse_bvh_text", "CHANNEL_NAMES"]

#: The six channel names BVH knows, spelled the usual way (matching is case-insensitive).
CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_CANON = {name.lower(): name for name in CHANNEL_NAMES}
_KEYWORDS = {"hierarchy", "root", "joint", "end", "endsite", "offset", "channels", "motion", "{", "}"}
_AXIS = {"X": 0, "Y": 1, "Z": 2}

_FRAMES_RE = re.compile(r"^\s*frames\s*:?\s*(.*?)\s*$", re.IGNORECASE)
_FRAME_TIME_RE = re.compile(r"^\s*frame\s*time\s*:?\s*(.*?)\s*$", re.IGNORECASE)


@dataclass
class Bvh:
    """A parsed BVH file: skeleton (names, parents, offsets, channels) and raw motion."""

    path: str
    names: list[str]
    parents: list[int]
    offsets: np.ndarray  # (J, 3) float64, file units
    channels: list[list[str]]  # per joint, canonical spelling, file order
    end_sites: dict[int, np.ndarray]  # joint -> (3,) end-site offset
    frame_time: float  # seconds
    motion: np.ndarray  # (F, C) float64, raw channel values
    #: First motion column of each joint's channels. Columns follow the order in which the
    #: CHANNELS statements appear in the file, which is joint order in every sane file; left
    #: as None it is computed that way.
    channel_start: list[int] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3)
        self.motion = np.asarray(self.motion, dtype=np.float64)
        if self.motion.ndim != 2:
            raise PrimocapError(f"motion must be (frames, channels), got {self.motion.shape}", self.path)
        J = len(self.names)
        if not (len(self.parents) == len(self.channels) == self.offsets.shape[0] == J):
            raise PrimocapError("names, parents, offsets and channels disagree on the joint count", self.path)
        for j, p in enumerate(self.parents):
            if not (p == -1 if j == 0 else 0 <= p < j):
                raise PrimocapError(f"joint {j} ({self.names[j]!r}) has invalid parent {p}", self.path)
        if self.channel_start is None:
            starts, c = [], 0
            for ch in self.channels:
                starts.append(c)
                c += len(ch)
            self.channel_start = starts
        total = sum(len(ch) for ch in self.channels)
        if self.motion.shape[1] != total:
            raise PrimocapError(
                f"motion has {self.motion.shape[1]} columns but the hierarchy declares {total} channels", self.path
            )

    # ---------------------------------------------------------------- basic properties
    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def num_channels(self) -> int:
        return int(self.motion.shape[1])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def timestamps(self) -> np.ndarray:
        """(F,) seconds: ``arange(F) * frame_time``."""
        return np.arange(self.num_frames, dtype=np.float64) * self.frame_time

    def children(self, j: int) -> list[int]:
        return [k for k, p in enumerate(self.parents) if p == j]

    def index(self, name: str) -> int:
        """Index of the joint called ``name`` (PrimocapError if there is none)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise PrimocapError(f"no joint named {name!r}", self.path) from None

    def calibration_frames(self, zero_share: float = 0.9, min_jump_deg: float = 30.0) -> int:
        """How many leading frames hold the skeleton's calibration pose instead of its motion.

        Some exporters (CMU's BVH conversions among them) write the rest pose as the first frame:
        nearly every rotation channel exactly 0, the motion's first pose one frame later and far
        from it. A frame counts as such when at least ``zero_share`` of the rotation channels
        that move in the file are exactly 0 in it, and the leading run of them counts when the
        next frame turns some joint by more than ``min_jump_deg`` (a motion that starts from the
        rest pose and leaves it smoothly keeps its first frame; 0 when every frame is one).
        """
        cols = [
            self.channel_start[j] + k
            for j, ch in enumerate(self.channels)
            for k, c in enumerate(ch)
            if c.endswith("rotation")
        ]
        rot = self.motion[:, cols]
        moving = (rot != 0).any(axis=0)
        if not moving.any():
            return 0
        rest = (rot[:, moving] == 0).mean(axis=1) >= zero_share
        if not rest[0] or rest.all():
            return 0
        n = int(np.argmin(rest))  # the first frame of the motion
        R = torch.from_numpy(replace(self, motion=self.motion[n - 1 : n + 1]).local_rotations())
        return n if math.degrees(float(rotation_angle(R[0], R[1]).max())) > min_jump_deg else 0

    def without_first(self, n: int) -> Bvh:
        """The file with its first ``n`` frames left out (times then start at the next one)."""
        if not 0 <= n < self.num_frames:
            raise PrimocapError(f"cannot leave out {n} of {self.num_frames} frames", self.path)
        return replace(self, motion=self.motion[n:])

    # ---------------------------------------------------------------- per-frame transforms
    def local_rotations(self) -> np.ndarray:
        """(F, J, 3, 3): each joint's rotation channels multiplied in file order (identity if none)."""
        F, J = self.num_frames, self.num_joints
        out = torch.eye(3, dtype=torch.float64).repeat(F, J, 1, 1)
        groups: dict[str, tuple[list[int], list[list[int]]]] = {}
        for j, chans in enumerate(self.channels):
            order, cols = "", []
            for k, ch in enumerate(chans):
                if ch.endswith("rotation"):
                    order += ch[0]
                    cols.append(self.channel_start[j] + k)
            if order:
                joints, colsets = groups.setdefault(order, ([], []))
                joints.append(j)
                colsets.append(cols)
        motion = torch.from_numpy(self.motion)
        for order, (joints, colsets) in groups.items():
            angles = motion[:, torch.tensor(colsets, dtype=torch.long)]  # (F, n, k)
            out[:, joints] = euler_to_rotmat(angles, order)
        return out.numpy()

    def local_translations(self) -> np.ndarray:
        """(F, J, 3): OFFSETs, with each axis that has a position channel replaced by its value."""
        out = np.broadcast_to(self.offsets, (self.num_frames, self.num_joints, 3)).copy()
        for j, chans in enumerate(self.channels):
            for k, ch in enumerate(chans):
                if ch.endswith("position"):
                    out[:, j, _AXIS[ch[0]]] = self.motion[:, self.channel_start[j] + k]
        return out

    def forward_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (F, J, 3, 3) and world positions (F, J, 3), file units."""
        R = torch.from_numpy(self.local_rotations())
        t = torch.from_numpy(self.local_translations())
        G = torch.empty_like(R)
        p = torch.empty_like(t)
        for j, par in enumerate(self.parents):
            if par < 0:
                G[:, j] = R[:, j]
                p[:, j] = t[:, j]
            else:
                G[:, j] = G[:, par] @ R[:, j]
                p[:, j] = p[:, par] + (G[:, par] @ t[:, j, :, None])[..., 0]
        return G.numpy(), p.numpy()

    # ---------------------------------------------------------------- rest pose
    def rest_positions(self) -> np.ndarray:
        """(J, 3) world positions with identity rotations and the OFFSETs only."""
        pos = np.zeros((self.num_joints, 3), dtype=np.float64)
        for j, par in enumerate(self.parents):
            pos[j] = self.offsets[j] + (pos[par] if par >= 0 else 0.0)
        return pos

    def end_site_positions_rest(self) -> dict[int, np.ndarray]:
        """World rest position of each end site, keyed by the joint that holds it."""
        rest = self.rest_positions()
        return {j: rest[j] + off for j, off in self.end_sites.items()}

    def end_site_positions(self) -> dict[int, np.ndarray]:
        """(F, 3) world position of each end site per frame, keyed by the joint that holds it."""
        G, p = self.forward_kinematics()
        return {j: p[:, j] + G[:, j] @ np.asarray(off, dtype=np.float64) for j, off in self.end_sites.items()}


# ==================================================================== reading
def read_bvh(path: str | Path, max_frames: int | None = None) -> Bvh:
    """Read a BVH file. ``max_frames`` reads only the first N frames (the rest is not checked)."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise PrimocapError(f"cannot read BVH file: {e.strerror or e}", path) from None
    text = data.decode("utf-8", errors="replace")
    return parse_bvh_text(text, str(path), max_frames=max_frames)


class _Tokens:
    """Whitespace tokens with their 1-based line numbers, produced lazily line by line."""

    def __init__(self, lines: list[str], eof_line: int):
        self.lines = lines
        self.eof_line = eof_line
        self.next_line = 0  # index of the next line to split
        self.buf: list[str] = []
        self.pos = 0
        self.line = 0  # 1-based line of the tokens in buf

    def _fill(self) -> bool:
        while self.pos >= len(self.buf):
            if self.next_line >= len(self.lines):
                return False
            self.buf = self.lines[self.next_line].split()
            self.pos = 0
            self.next_line += 1
            self.line = self.next_line
        return True

    def peek(self) -> str | None:
        return self.buf[self.pos] if self._fill() else None

    def next(self) -> tuple[str | None, int]:
        if not self._fill():
            return None, self.eof_line
        tok = self.buf[self.pos]
        self.pos += 1
        return tok, self.line

    def rest_of_line(self) -> list[str]:
        """The remaining tokens on the current line (consumed)."""
        rest = self.buf[self.pos :]
        self.pos = len(self.buf)
        return rest


def _describe(tok: str | None) -> str:
    return "end of file" if tok is None else repr(tok if len(tok) <= 40 else tok[:40] + "...")


def parse_bvh_text(text: str, path: str = "<string>", max_frames: int | None = None) -> Bvh:
    """Parse the text of a BVH file (see the module docstring). ``path`` is used in messages."""

    def fail(msg: str, line: int | None = None, hint: str | None = None):
        where = f"line {max(line, 1)}: " if line is not None else ""
        raise PrimocapError(where + msg, path, hint) from None

    if not isinstance(text, str):
        fail(f"expected text, got {type(text).__name__}")
    if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 1):
        fail(f"max_frames must be a positive integer, got {max_frames!r}")
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    eof_line = max(1, len(lines) - (lines[-1] == ""))  # the last line an editor shows
    toks = _Tokens(lines, eof_line)

    # ------------------------------------------------------------ HIERARCHY
    tok, line = toks.next()
    if tok is None:
        fail("empty file: expected HIERARCHY", 1)
    if tok.lower() != "hierarchy":
        fail(f"missing HIERARCHY: the file starts with {_describe(tok)}", line)

    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float] | None] = []
    channels: list[list[str] | None] = []
    channel_start: list[int] = []
    end_sites: dict[int, np.ndarray] = {}
    opened_at: list[int] = []
    seen: dict[str, int] = {}
    n_channels = 0

    def read_offset(owner: str, line: int) -> list[float]:
        vals: list[str] = []
        while True:  # the numbers that follow on the same line, up to a keyword or brace
            nxt = toks.peek()
            if nxt is None or toks.line != line or nxt.lower() in _KEYWORDS:
                break
            vals.append(toks.next()[0])
        if len(vals) != 3:
            fail(f"OFFSET of {owner} needs 3 numbers, found {len(vals)}", line)
        out = []
        for v in vals:
            try:
                x = float(v)
            except ValueError:
                fail(f"non-numeric value {_describe(v)} in OFFSET of {owner}", line)
            if not math.isfinite(x):
                fail(f"non-finite value {_describe(v)} in OFFSET of {owner}", line)
            out.append(x)
        return out

    def read_channels(j: int, line: int) -> list[str]:
        cnt_tok, cline = toks.next()
        if cnt_tok is None:
            fail("unexpected end of file after CHANNELS", cline)
        try:
            count = int(cnt_tok)
        except ValueError:
            fail(f"CHANNELS of {names[j]!r} must be followed by a channel count, found {_describe(cnt_tok)}", cline)
        if count < 0:
            fail(f"negative CHANNELS count {count} for {names[j]!r}", cline)
        chans: list[str] = []
        while True:
            nxt = toks.peek()
            if nxt is None or nxt.lower() in _KEYWORDS:
                break
            if len(chans) >= count and toks.line != line:
                break  # leave it for the caller to complain about
            canon = _CHANNEL_CANON.get(nxt.lower())
            _, nline = toks.next()
            if canon is None:
                fail(
                    f"unknown channel name {_describe(nxt)} for {names[j]!r}",
                    nline,
                    hint="expected one of " + ", ".join(CHANNEL_NAMES),
                )
            if canon in chans:
                fail(f"duplicate channel {canon} for {names[j]!r}", nline)
            chans.append(canon)
        if len(chans) != count:
            fail(f"CHANNELS of {names[j]!r} says {count} but lists {len(chans)} channel names", line)
        return chans

    # ------------------------------------------------------------ joints (iterative, no recursion)
    tok, line = toks.next()
    if tok is None or tok.lower() != "root":
        if tok is not None and tok.lower() == "motion":
            fail("no joints: expected ROOT after HIERARCHY, found MOTION", line)
        fail(f"no joints: expected ROOT after HIERARCHY, found {_describe(tok)}", line)

    stack: list[int] = []  # open joints; -2 marks an open End Site
    end_site_offset: list[float] | None = None
    end_site_line = 0
    pending: tuple[str, int] | None = ("root", line)  # a ROOT/JOINT keyword to read the name of
    while True:
        if pending is not None:
            kind, kline = pending
            pending = None
            name_toks: list[str] = []  # the rest of the line, up to a '{'
            while True:
                nxt = toks.peek()
                if nxt is None or toks.line != kline or nxt == "{":
                    break
                name_toks.append(toks.next()[0])
            brace_on_line = nxt == "{" and toks.line == kline
            if brace_on_line:
                toks.next()
            if not name_toks:
                fail(f"{kind.upper()} without a name", kline)
            name = " ".join(name_toks)
            if name in seen:
                fail(f"duplicate joint name {name!r} (first defined at line {seen[name]})", kline)
            if not brace_on_line:
                btok, bline = toks.next()
                if btok != "{":
                    fail(f"expected '{{' after {kind.upper()} {name!r}, found {_describe(btok)}", bline)
            seen[name] = kline
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append(None)
            channel_start.append(n_channels)
            opened_at.append(kline)
            stack.append(len(names) - 1)
            continue

        tok, line = toks.next()
        if tok is None:
            if stack[-1] == -2:
                inner = f"the End Site of {names[stack[-2]]!r} opened at line {end_site_line}"
            else:
                inner = f"joint {names[stack[-1]]!r} opened at line {opened_at[stack[-1]]}"
            fail(f"unexpected end of file: {len(stack)} unclosed '{{' (innermost: {inner}; unbalanced braces)", line)
        low = tok.lower()
        top = stack[-1]
        if top == -2:  # inside an End Site: only OFFSET and '}'
            owner = stack[-2]
            if low == "offset":
                if end_site_offset is not None:
                    fail(f"second OFFSET in the End Site of {names[owner]!r}", line)
                end_site_offset = read_offset(f"the End Site of {names[owner]!r}", line)
            elif tok == "}":
                if end_site_offset is None:
                    fail(f"End Site of {names[owner]!r} has no OFFSET", line)
                end_sites[owner] = np.array(end_site_offset, dtype=np.float64)
                end_site_offset = None
                stack.pop()
            else:
                fail(f"unexpected {_describe(tok)} in the End Site of {names[owner]!r} (expected OFFSET or '}}')", line)
            continue

        j = top
        if low == "offset":
            if offsets[j] is not None:
                fail(f"second OFFSET for {names[j]!r}", line)
            offsets[j] = read_offset(repr(names[j]), line)
        elif low == "channels":
            if channels[j] is not None:
                fail(f"second CHANNELS for {names[j]!r}", line)
            chans = read_channels(j, line)
            channels[j] = chans
            channel_start[j] = n_channels
            n_channels += len(chans)
        elif low == "joint":
            pending = ("joint", line)
        elif low in ("end", "endsite"):
            if low == "end":
                site, sline = toks.next()
                if site is None or site.lower() != "site":
                    fail(f"expected 'Site' after 'End', found {_describe(site)}", sline)
            btok, bline = toks.next()
            if btok != "{":
                fail(f"expected '{{' after End Site, found {_describe(btok)}", bline)
            if j in end_sites:
                fail(f"{names[j]!r} has more than one End Site", line)
            end_site_line = line
            stack.append(-2)
        elif tok == "}":
            if offsets[j] is None:
                fail(f"joint {names[j]!r} (line {opened_at[j]}) has no OFFSET", line)
            if channels[j] is None:
                channels[j] = []
            stack.pop()
            if not stack:
                break
        elif low == "root":
            fail("ROOT inside another joint (expected JOINT)", line)
        elif low == "motion":
            fail(f"MOTION before the hierarchy is closed: {len(stack)} unclosed '{{' (unbalanced braces)", line)
        else:
            fail(f"unexpected {_describe(tok)} in joint {names[j]!r}", line)

    # ------------------------------------------------------------ MOTION header
    tok, line = toks.next()
    if tok is None:
        fail("missing MOTION section", line)
    if tok.lower() == "root":
        fail("more than one ROOT: multi-skeleton BVH files are not supported", line)
    if tok == "}":
        fail("unexpected '}' after the hierarchy (unbalanced braces)", line)
    if tok.lower() != "motion":
        fail(f"expected MOTION after the hierarchy, found {_describe(tok)}", line)
    extra = toks.rest_of_line()
    if extra:
        fail(f"unexpected {_describe(extra[0])} after MOTION", line)

    def next_nonblank(i: int) -> int:
        while i < len(lines) and not lines[i].strip():
            i += 1
        return i

    i = next_nonblank(toks.next_line)
    if i >= len(lines):
        fail("missing 'Frames:' line after MOTION", eof_line)
    m = _FRAMES_RE.match(lines[i])
    if m is None:
        fail(f"expected 'Frames: N', found {_describe(lines[i].strip())}", i + 1)
    try:
        declared = int(m.group(1))
    except ValueError:
        fail(f"invalid Frames count {_describe(m.group(1))}", i + 1)
    if declared < 0:
        fail(f"negative Frames count {declared}", i + 1)
    if declared == 0:
        fail("no frames (Frames: 0)", i + 1)

    i = next_nonblank(i + 1)
    if i >= len(lines):
        fail("missing 'Frame Time:' line", eof_line)
    m = _FRAME_TIME_RE.match(lines[i])
    if m is None:
        fail(f"expected 'Frame Time: seconds', found {_describe(lines[i].strip())}", i + 1)
    try:
        frame_time = float(m.group(1))
    except ValueError:
        fail(f"invalid Frame Time {_describe(m.group(1))}", i + 1)
    if not math.isfinite(frame_time) or frame_time <= 0:
        fail(f"Frame Time must be a positive finite number of seconds, got {m.group(1)}", i + 1)

    if n_channels == 0:
        fail("the hierarchy declares no CHANNELS at all, so there is no motion to read", i + 1)

    # ------------------------------------------------------------ MOTION data
    # Some writers put one frame more in the file than 'Frames:' says (Boxing_Toes.bvh in the
    # CMU-style dev set: 3069 declared, 3070 complete lines). Exactly one extra complete line
    # is accepted with a warning; anything more is an error.
    need = declared if max_frames is None else min(declared, max_frames)
    limit = declared + 1 if max_frames is None else min(declared + 1, max_frames)
    C = n_channels
    values: list[str] = []
    data_lines: list[int] = []  # 0-based index of each frame's line
    k = i + 1
    n = len(lines)
    while k < n and len(data_lines) < limit:
        parts = lines[k].split()
        if parts:
            if len(parts) != C:
                last = next_nonblank(k + 1) >= n
                fail(
                    f"frame {len(data_lines) + 1}: expected {C} values, found {len(parts)}",
                    k + 1,
                    hint="the file looks truncated" if last and len(parts) < C else None,
                )
            values.extend(parts)
            data_lines.append(k)
        k += 1
    found = len(data_lines)
    if found < need:
        fail(f"truncated file: found {found} frames, 'Frames:' declares {declared}", eof_line)
    if found == declared + 1:
        extra_i = next_nonblank(k)
        if extra_i < n:
            fail(
                f"more data than 'Frames:' declares ({declared}): found more than {declared + 1} "
                f"data lines, the first extra one here",
                data_lines[declared] + 1,
            )
        warnings.warn(
            f"{path}: 'Frames:' declares {declared} frames but the file has {found} complete "
            f"data lines; reading all {found}",
            stacklevel=3,
        )

    try:
        motion = np.array(values, dtype=np.float64).reshape(found, C)
    except (ValueError, OverflowError, TypeError):
        for f_idx, li in enumerate(data_lines):  # slow path, only to locate the bad value
            for v in lines[li].split():
                try:
                    float(v)
                except ValueError:
                    fail(f"frame {f_idx + 1}: non-numeric value {_describe(v)}", li + 1)
        fail("could not convert the MOTION data to numbers", i + 2)
    if not np.isfinite(motion).all():
        f_idx, c_idx = np.argwhere(~np.isfinite(motion))[0]
        fail(
            f"frame {f_idx + 1}: non-finite value {motion[f_idx, c_idx]} in channel {c_idx + 1}",
            data_lines[f_idx] + 1,
        )

    return Bvh(
        path=path,
        names=names,
        parents=parents,
        offsets=np.array(offsets, dtype=np.float64).reshape(-1, 3),
        channels=[list(c) for c in channels],
        end_sites=end_sites,
        frame_time=frame_time,
        motion=motion,
        channel_start=channel_start,
    )
