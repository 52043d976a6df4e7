"""BVH (Biovision Hierarchy) reading and writing.

Why a hand-written parser: the hierarchy part is tiny and needs precise, line-numbered errors for
users; the MOTION block is large (Bandai clips hold thousands of frames x 132 channels) and is parsed
in chunks by numpy's C `loadtxt` into one preallocated array, after the declared frame and channel counts have been checked
against the size of the text that is really there, so a lying header can never make us allocate
more than the file itself justifies.

Conventions (the ones the shared Bandai and Mixamo files, Blender and MotionBuilder use):
- Units are whatever the file uses (centimetres for the shared data); angles in the file are degrees,
  everything returned here is radians / rotation matrices.
- Rotation channels compose in the order listed: "Zrotation Xrotation Yrotation" gives
  R = Rz @ Rx @ Ry (intrinsic), acting on column vectors.
- Position channels *replace* the matching OFFSET component (they are absolute local translations);
  components without a position channel come from OFFSET. The shared Mixamo files rely on this
  (root OFFSET y = 83.2, root Yposition = 81.4 in the T-pose), so do Bandai's (Hips Yposition ~ 93).
"""

from __future__ import annotations

import gzip
import io
import math
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from flowcore.base.atomic import atomic_write_bytes
from flowcore.base.errors import BVHError

MAX_JOINTS = 1024
MAX_FRAMES = 10_000_000
#: Largest (decompressed) BVH text we accept, bytes (~25 min of a 88-joint rig at 60 fps). Bounds
#: memory for any input, incl. gzip bombs: peak use is about this plus the MAX_VALUES array.
MAX_BYTES = 512 << 20
#: Largest HIERARCHY section, characters (1024 deeply indented joints fit easily).
MAX_HIERARCHY_CHARS = 16 << 20
#: Longest HIERARCHY line, characters.
MAX_LINE_CHARS = 1 << 20
#: Most MOTION values (frames x channels) we accept: 200 MB as float64, ~25 min of a 88-joint rig at
#: 60 fps. With MAX_BYTES this bounds the parse (values are read in chunks into one preallocated array,
#: so peak use is about the text plus this array) and what later stages allocate per frame and joint.
MAX_VALUES = 25_000_000
#: Frame rates we accept (Frame Time 0.001 .. 1 s): outside this a file is broken, not slow or fast.
FPS_RANGE = (1.0, 1000.0)
#: Largest magnitude of an OFFSET or MOTION value (cm or degrees): 1e7 cm is 100 km; beyond, later
#: products overflow to inf, so such a file is refused here, naming its line.
MAX_ABS_VALUE = 1e7

_CHANNELS = {
    "xposition": "Xposition", "yposition": "Yposition", "zposition": "Zposition",
    "xrotation": "Xrotation", "yrotation": "Yrotation", "zrotation": "Zrotation",
}
_AXIS = {"X": 0, "Y": 1, "Z": 2}
_KEYWORDS = {"OFFSET", "CHANNELS", "JOINT", "End", "}", "{", "ROOT", "MOTION"}
_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


@dataclass
class BVHJoint:
    """One joint of the hierarchy, in file (depth-first) order."""

    name: str
    parent: int  # index into BVH.joints, -1 for the root
    offset: np.ndarray  # [3] float64, file units (cm)
    channels: list[str] = field(default_factory=list)  # e.g. ["Xposition", ..., "Zrotation", "Xrotation", "Yrotation"]
    end_site: np.ndarray | None = None  # [3] offset of the End Site, if any

    @property
    def rotation_order(self) -> str:
        """Axes of the rotation channels in file order, e.g. "ZXY" ("" if none)."""
        return "".join(c[0] for c in self.channels if c.endswith("rotation"))


@dataclass
class BVH:
    """A parsed BVH file. `motion` holds the raw channel values (degrees for rotations)."""

    joints: list[BVHJoint]
    frame_time: float  # seconds per frame
    motion: np.ndarray  # [T, total_channels] float64
    path: str | None = None

    # ----- convenience views -------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def parents(self) -> np.ndarray:
        """[J] int64, -1 for the root; parents[j] < j."""
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def offsets(self) -> np.ndarray:
        """[J, 3] float64 OFFSET values (file units)."""
        return np.stack([j.offset for j in self.joints]) if self.joints else np.zeros((0, 3))

    def channel_columns(self) -> list[dict[str, int]]:
        """Per joint: channel name -> column of `motion`."""
        cols, k = [], 0
        for j in self.joints:
            cols.append({c: k + i for i, c in enumerate(j.channels)})
            k += len(j.channels)
        return cols

    # ----- contract methods --------------------------------------------------------------------
    def local_rotations(self) -> np.ndarray:
        """[T, J, 3, 3] float64 local rotation matrices (identity for joints without rotation channels).

        Joints that share a rotation-channel layout are converted together (vectorised over T and J).
        """
        T, J = self.n_frames, len(self.joints)
        out = np.empty((T, J, 3, 3))
        out[:] = np.eye(3)
        cols = self.channel_columns()
        groups: dict[str, list[int]] = {}
        for ji, j in enumerate(self.joints):
            order = j.rotation_order
            if order:
                groups.setdefault(order, []).append(ji)
        for order, idx in groups.items():
            col = np.array([[cols[ji][a + "rotation"] for a in order] for ji in idx])  # [n, k]
            angles = np.deg2rad(self.motion[:, col])  # [T, n, k]
            m = _axis_rotation(order[0], angles[..., 0])
            for i in range(1, len(order)):
                m = m @ _axis_rotation(order[i], angles[..., i])
            out[:, idx] = m
        return out

    def local_translations(self) -> np.ndarray:
        """[T, J, 3] float64: position channels where present, else the OFFSET component."""
        T, J = self.n_frames, len(self.joints)
        out = np.broadcast_to(self.offsets, (T, J, 3)).copy()
        cols = self.channel_columns()
        for ji, j in enumerate(self.joints):
            for a, ax in _AXIS.items():
                c = cols[ji].get(a + "position")
                if c is not None:
                    out[:, ji, ax] = self.motion[:, c]
        return out

    def root_positions(self) -> np.ndarray:
        """[T, 3] float64 root translation: root position channels where present, else root OFFSET."""
        if not self.joints:
            return np.zeros((self.n_frames, 3))
        cols = self.channel_columns()[0]
        out = np.broadcast_to(self.joints[0].offset, (self.n_frames, 3)).copy()
        for a, ax in _AXIS.items():
            c = cols.get(a + "position")
            if c is not None:
                out[:, ax] = self.motion[:, c]
        return out


def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """Elementary rotation(s) about one axis, angle [...] radians -> [..., 3, 3]."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.zeros(angle.shape + (3, 3))
    i = _AXIS[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    m[..., i, i] = 1.0
    m[..., j, j] = c
    m[..., k, k] = c
    m[..., j, k] = -s
    m[..., k, j] = s
    return m


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------
def _read_raw(path: Path, limit: int = MAX_BYTES) -> tuple[bytes, bool]:
    """At most `limit` bytes of the file's (decompressed) text and whether that is all of it; gzip by
    magic bytes (or .gz suffix). Only regular files are opened (a FIFO would block, /dev/zero never
    ends), and a gzip stream is decompressed no further than limit + 1 bytes."""
    import stat

    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            kind = ("a folder" if stat.S_ISDIR(st.st_mode) else "a named pipe (FIFO)" if stat.S_ISFIFO(st.st_mode)
                    else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "not a regular file")
            raise BVHError(f"is {kind}; expected a .bvh or .bvh.gz file", path, None)
        with open(path, "rb") as f:
            head = f.read(2)
        if head == b"\x1f\x8b" or path.suffix == ".gz":
            with gzip.open(path, "rb") as g:
                raw = g.read(limit + 1)
        else:
            if st.st_size > MAX_BYTES:
                raise BVHError(f"file is larger than the {MAX_BYTES} byte limit for BVH text", path, None)
            with open(path, "rb") as f:
                raw = f.read(limit + 1)
    except BVHError:
        raise
    except (OSError, EOFError, zlib.error) as e:  # gzip.BadGzipFile is an OSError
        raise BVHError(f"cannot read file ({type(e).__name__}: {getattr(e, 'strerror', None) or e})", path, None) from None
    return raw, len(raw) <= limit  # not sliced: a copy of a large text would double the peak


def _read_text(path: Path) -> str:
    """File -> text, at most MAX_BYTES (decompressed), gzip by magic bytes (or .gz suffix)."""
    raw, complete = _read_raw(path, MAX_BYTES)
    if not complete:
        raise BVHError(f"decompressed text exceeds the {MAX_BYTES} byte limit for BVH text", path, None)
    return _decode(raw)


def _decode(raw: bytes) -> str:
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")  # names may be in a legacy encoding; numbers are ASCII anyway
    if text.startswith("\ufeff"):
        text = text[1:]
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


_MOTION_RE = re.compile(r"^[ \t]*MOTION[ \t]*$", re.M)
_BRACES_RE = re.compile(r"([{}])")


def _iter_lines(text: str, start_line: int = 1):
    """(line number, line) without materialising a list of all lines (bounded memory)."""
    pos, ln, n = 0, start_line, len(text)
    while pos <= n:
        nl = text.find("\n", pos)
        if nl < 0:
            nl = n
        yield ln, text[pos:nl]
        pos, ln = nl + 1, ln + 1


class _Tokens:
    """Whitespace tokens of the HIERARCHY section with their line numbers (braces split off),
    produced one line at a time so that garbage input never builds a huge token list."""

    def __init__(self, text: str, path: Path):
        self.path = path
        self.lines = _iter_lines(text)
        self.buf: list[tuple[str, int]] = []
        self.i = 0
        self.last_line = max(1, text.count("\n") + 1)

    def _fill(self) -> bool:
        while self.i >= len(self.buf):
            nxt = next(self.lines, None)
            if nxt is None:
                return False
            ln, line = nxt
            if len(line) > MAX_LINE_CHARS:
                raise BVHError(f"HIERARCHY line longer than {MAX_LINE_CHARS} characters", self.path, ln)
            self.buf = [(t, ln) for t in _BRACES_RE.sub(r" \1 ", line).split()]
            self.i = 0
        return True

    def peek(self) -> tuple[str, int] | None:
        return self.buf[self.i] if self._fill() else None

    def next(self, what: str) -> tuple[str, int]:
        if not self._fill():
            hint = " (unbalanced braces?)" if "'}'" in what else ""
            raise BVHError(f"unexpected end of HIERARCHY, expected {what}{hint}", self.path, self.last_line)
        t = self.buf[self.i]
        self.i += 1
        return t

    def expect(self, word: str) -> int:
        t, ln = self.next(repr(word))
        if t != word:
            raise BVHError(f"expected {word!r}, found {t!r}", self.path, ln)
        return ln

    def rest_of_line(self, line: int) -> list[str]:
        """Remaining tokens of the current line (up to a brace): the buffer always holds one line."""
        out = []
        while self.i < len(self.buf) and self.buf[self.i][1] == line and self.buf[self.i][0] not in "{}":
            out.append(self.buf[self.i][0])
            self.i += 1
        return out

    def number(self, what: str) -> float:
        t, ln = self.next(what)
        try:
            v = float(t)
        except ValueError:
            raise BVHError(f"expected a number for {what}, found {t[:40]!r}", self.path, ln) from None
        if not math.isfinite(v):
            raise BVHError(f"{what} must be finite, found {t[:40]!r}", self.path, ln)
        if abs(v) > MAX_ABS_VALUE:
            raise BVHError(f"{what} {t[:40]} is out of range: expected at most {MAX_ABS_VALUE:g} in magnitude",
                           self.path, ln)
        return v


def _parse_hierarchy(text: str, path: Path) -> list[BVHJoint]:
    tk = _Tokens(text, path)
    first = tk.peek()
    if first is None or first[0] != "HIERARCHY":
        # Not a BVH file (e.g. a .bvh symlink to /etc/passwd): say so without quoting its text, so
        # that no file's contents reach an error page or manifest.
        raise BVHError("not a BVH file: expected 'HIERARCHY' as its first word (its text is not shown)",
                       path, first[1] if first else 1)
    tk.expect("HIERARCHY")
    joints: list[BVHJoint] = []
    names: dict[str, int] = {}
    stack: list[int] = []  # open joints (explicit stack: no recursion limit on deep chains)
    has_offset: list[bool] = []
    joint_line: list[int] = []
    has_channels: list[bool] = []
    has_children: list[bool] = []

    def open_joint(kind: str, ln: int) -> None:
        name_toks = tk.rest_of_line(ln)
        if not name_toks:
            raise BVHError(f"{kind} needs a joint name", path, ln)
        name = " ".join(name_toks)
        if name in names:
            raise BVHError(f"duplicate joint name {name!r} (first at joint {names[name]})", path, ln)
        if len(joints) >= MAX_JOINTS:
            raise BVHError(f"more than {MAX_JOINTS} joints", path, ln)
        tk.expect("{")
        parent = stack[-1] if stack else -1
        if parent >= 0:
            has_children[parent] = True
        names[name] = len(joints)
        joints.append(BVHJoint(name=name, parent=parent, offset=np.zeros(3), channels=[], end_site=None))
        joint_line.append(ln)
        has_offset.append(False)
        has_channels.append(False)
        has_children.append(False)
        stack.append(len(joints) - 1)

    t, ln = tk.next("'ROOT'")
    if t != "ROOT":
        raise BVHError(f"expected 'ROOT', found {t!r}", path, ln)
    open_joint("ROOT", ln)
    while stack:
        t, ln = tk.next("'}' closing joint " + repr(joints[stack[-1]].name))
        cur = stack[-1]
        j = joints[cur]
        if t == "OFFSET":
            if has_offset[cur]:
                raise BVHError(f"second OFFSET in joint {j.name!r}", path, ln)
            j.offset = np.array([tk.number("OFFSET x"), tk.number("OFFSET y"), tk.number("OFFSET z")])
            has_offset[cur] = True
        elif t == "CHANNELS":
            if has_channels[cur]:
                raise BVHError(f"second CHANNELS in joint {j.name!r}", path, ln)
            nt, nln = tk.next("channel count")
            if not re.fullmatch(r"[0-9]{1,3}", nt) or int(nt) > 6:
                raise BVHError(f"channel count must be an integer 0..6, found {nt!r}", path, nln)
            n = int(nt)
            chans: list[str] = []
            for k in range(n):
                ct, cln = tk.next(f"channel name {k + 1} of {n}")
                canon = _CHANNELS.get(ct.lower())
                if canon is None and ct in _KEYWORDS:
                    raise BVHError(f"CHANNELS of joint {j.name!r} declares {n} channels but lists {k}", path, cln)
                if canon is None:
                    raise BVHError(
                        f"unknown channel {ct!r} in joint {j.name!r} ({n} channels declared); expected one of "
                        "Xposition Yposition Zposition Xrotation Yrotation Zrotation", path, cln)
                if canon in chans:
                    raise BVHError(f"channel {canon} listed twice in joint {j.name!r}", path, cln)
                chans.append(canon)
            nxt = tk.peek()
            if nxt is not None and nxt[1] == ln and nxt[0].lower() in _CHANNELS:
                raise BVHError(f"more channel names than the declared {n} in joint {j.name!r}", path, ln)
            j.channels = chans
            has_channels[cur] = True
        elif t == "JOINT":
            if not has_offset[cur]:
                raise BVHError(f"joint {j.name!r} has no OFFSET before its children", path, ln)
            open_joint("JOINT", ln)
        elif t == "End":
            sln = tk.expect("Site")
            tk.rest_of_line(sln)  # some exporters name End Sites: ignore the name
            if j.end_site is not None:
                raise BVHError(f"second End Site in joint {j.name!r}", path, ln)
            tk.expect("{")
            tk.expect("OFFSET")
            j.end_site = np.array([tk.number("End Site x"), tk.number("End Site y"), tk.number("End Site z")])
            tk.expect("}")
        elif t == "}":
            if not has_offset[cur]:
                raise BVHError(f"joint {j.name!r} has no OFFSET", path, joint_line[cur])
            stack.pop()
        elif t in ("ROOT", "MOTION", "{"):
            raise BVHError(f"unexpected {t!r} inside joint {j.name!r} (unbalanced braces?)", path, ln)
        else:
            raise BVHError(f"unexpected token {t!r} in joint {j.name!r}; expected OFFSET, CHANNELS, JOINT, "
                           "End Site or '}'", path, ln)
    extra = tk.peek()
    if extra is not None:
        what = "a second ROOT (multiple roots are not supported)" if extra[0] == "ROOT" else repr(extra[0])
        raise BVHError(f"unexpected {what} after the root joint closed; expected MOTION", path, extra[1])
    return joints


def _locate_data_error(rest: str, first_line: int, n_frames: int, n_ch: int, path: Path) -> BVHError:
    """Slow path, only on failure: find the first line that makes the MOTION data invalid."""
    count = 0
    last_ln = first_line
    max_len = 64 * (n_ch + 16)  # no real number needs 64 characters
    for ln, line in _iter_lines(rest, first_line):
        if len(line) > max_len:
            return BVHError(f"MOTION line of {len(line)} characters is too long for {n_ch} values", path, ln)
        toks = line.split()
        if not toks:
            continue
        last_ln = ln
        for t in toks:
            if not _NUMBER_RE.fullmatch(t):
                if t.lower().lstrip("+-") in ("nan", "inf", "infinity"):
                    return BVHError(f"non-finite value {t!r} in MOTION data", path, ln)
                return BVHError(f"non-numeric value {t[:40]!r} in MOTION data", path, ln)
            if not math.isfinite(float(t)):
                return BVHError(f"non-finite value {t[:40]!r} in MOTION data", path, ln)
            if abs(float(t)) > MAX_ABS_VALUE:
                return BVHError(f"value {t[:40]} in MOTION data is out of range: expected at most "
                                f"{MAX_ABS_VALUE:g} in magnitude", path, ln)
        frame = count // n_ch if n_ch else 0
        if frame >= n_frames:
            return BVHError(f"more MOTION data than the declared {n_frames} frames x {n_ch} channels", path, ln)
        if len(toks) != n_ch:
            return BVHError(f"frame {frame + 1} has {len(toks)} values, expected {n_ch} "
                            "(the channel counts of the hierarchy)", path, ln)
        count += len(toks)
    if count < n_frames * n_ch:
        return BVHError(f"truncated MOTION data: {count // max(n_ch, 1)} frames found, {n_frames} declared",
                        path, last_ln)
    return BVHError("invalid MOTION data", path, last_ln)


def _header_line(lines: list[str], k: int, start_line: int, label: str, path: Path) -> tuple[str, int]:
    """Next non-empty line after index k must start with `label`; returns (value text, index)."""
    while k < len(lines) and not lines[k].strip():
        k += 1
    if k >= len(lines):
        raise BVHError(f"missing '{label}' line after MOTION", path, start_line + max(len(lines) - 1, 0))
    line = lines[k].strip()
    m = re.match(re.escape(label).replace(r"\ ", r"\s+") + r"\s*(.*)$", line, re.I)
    if m is None:
        raise BVHError(f"expected '{label} <value>', found {line[:60]!r}", path, start_line + k)
    return m.group(1).strip(), k


def read_bvh(path: str | Path) -> BVH:
    """Read a .bvh or .bvh.gz file.

    Raises BVHError(msg, path, line) for every malformed input; memory use is bounded: at most
    MAX_BYTES of text are read (and no more than the declared frame count justifies, so a gzip bomb
    is refused after decompressing what its header promises), MAX_VALUES numbers are kept, and the
    declared frame count is checked against the data that is really there before any array of that
    size exists. Peak use is about the text plus the [frames, channels] float64 array.
    """
    path = Path(path)
    raw, complete = _read_raw(path, _HEAD_BYTES)
    if not complete:
        # A large file (or a gzip bomb): read only as much as its header justifies. Each frame line
        # holds n_ch values of at most 64 characters each (as _locate_data_error assumes).
        n_frames, n_ch = _parse(_decode(raw), path, header_only=True)
        limit = min(MAX_BYTES, _HEAD_BYTES + n_frames * 64 * (n_ch + 16))
        del raw
        raw, complete = _read_raw(path, limit)
        if not complete:
            if limit == MAX_BYTES:
                raise BVHError(f"decompressed text exceeds the {MAX_BYTES} byte limit for BVH text", path, None)
            raise BVHError(f"more text than {n_frames} frames x {n_ch} channels can fill (over {limit} bytes): the "
                           "'Frames:' count is wrong or the file is not a BVH", path, None)
    text = _decode(raw)
    del raw
    return _parse(text, path)


#: Bytes read first: the largest HIERARCHY plus the MOTION header lines.
_HEAD_BYTES = MAX_HIERARCHY_CHARS + 8192


def _parse(text: str, path: Path, header_only: bool = False):
    """BVH text -> BVH; with header_only, stop after the MOTION header and return (frames, channels)."""
    m = _MOTION_RE.search(text, 0, MAX_HIERARCHY_CHARS + 16)
    if m is None:
        if len(text) > MAX_HIERARCHY_CHARS:
            raise BVHError(f"no MOTION line within the first {MAX_HIERARCHY_CHARS} characters", path, None)
        # parse the hierarchy anyway: its error (e.g. unbalanced braces) is more precise
        _parse_hierarchy(text, path)
        raise BVHError("missing MOTION section", path, text.rstrip().count("\n") + 1)
    hier = text[: m.start()]
    joints = _parse_hierarchy(hier, path)
    motion_line = hier.count("\n") + 1

    # "Frames:" and "Frame Time:" lines
    pos = m.end()
    head = text[pos: pos + 4096].split("\n")
    # head[0] is the rest of the MOTION line (empty)
    fv, k = _header_line(head, 1, motion_line, "Frames:", path)
    if not re.fullmatch(r"[0-9]+", fv):
        raise BVHError(f"frame count must be a non-negative integer, found {fv[:40]!r}", path, motion_line + k)
    frames_line = motion_line + k
    n_frames = int(fv) if len(fv) <= 18 else MAX_FRAMES + 1
    if n_frames > MAX_FRAMES:
        raise BVHError(f"declared frame count {fv[:40]} exceeds the limit {MAX_FRAMES}", path, motion_line + k)
    tv, k = _header_line(head, k + 1, motion_line, "Frame Time:", path)
    try:
        frame_time = float(tv)
    except ValueError:
        raise BVHError(f"frame time must be a number of seconds, found {tv[:40]!r}", path, motion_line + k) from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BVHError(f"frame time must be a positive number of seconds, found {tv[:40]!r}", path, motion_line + k)
    lo, hi = FPS_RANGE
    if not (1.0 / hi <= frame_time <= 1.0 / lo):
        raise BVHError(f"frame time {tv[:40]} s is {1.0 / frame_time:.3g} fps; expected {lo:g} to {hi:g} fps "
                       f"(Frame Time {1.0 / hi:g} to {1.0 / lo:g})", path, motion_line + k)
    if header_only:
        n_ch = sum(len(j.channels) for j in joints)
        if n_frames * n_ch > MAX_VALUES:
            raise BVHError(f"{n_frames} frames x {n_ch} channels is more than the limit of {MAX_VALUES} MOTION "
                           "values (about 25 minutes of a 88-joint rig at 60 fps); split the clip", path, frames_line)
        return n_frames, n_ch
    if k + 1 < len(head):
        data_start = pos + sum(len(s) + 1 for s in head[: k + 1])
    elif pos + 4096 >= len(text):  # the file ends on the Frame Time line
        data_start = len(text)
    else:
        raise BVHError("'Frame Time' line is too long", path, motion_line + k)
    first_data_line = motion_line + k + 1
    n_data = len(text) - data_start

    n_ch = sum(len(j.channels) for j in joints)
    # Each value needs >= 1 character plus 1 separator: refuse headers that promise more than is there.
    if n_frames * n_ch * 2 - 1 > n_data:
        raise BVHError(f"truncated MOTION data: {n_frames} frames x {n_ch} channels declared, but only "
                       f"{n_data} characters of data follow", path, text.rstrip().count("\n") + 1)
    if n_ch == 0 and n_frames > 0:
        raise BVHError(f"{n_frames} frames declared but no joint has CHANNELS", path, frames_line)
    if n_frames * n_ch > MAX_VALUES:
        raise BVHError(f"{n_frames} frames x {n_ch} channels is more than the limit of {MAX_VALUES} MOTION "
                       "values (about 25 minutes of a 88-joint rig at 60 fps); split the clip", path, frames_line)
    motion = _parse_motion(text, data_start, first_data_line, n_frames, n_ch, path)
    return BVH(joints=joints, frame_time=frame_time, motion=motion, path=str(path))


#: Characters of MOTION text parsed per numpy call (bounds the temporary list of lines).
_CHUNK_CHARS = 8 << 20


def _parse_motion(text: str, start: int, first_line: int, n_frames: int, n_ch: int, path: Path) -> np.ndarray:
    """MOTION rows of `text[start:]` -> [n_frames, n_ch] float64, read in chunks of whole lines into
    one preallocated array (its size checked by the caller), so no copy of the text and no list of
    all its lines is ever made. Any problem is located by _locate_data_error (file and line)."""
    motion = np.empty((n_frames, n_ch), dtype=np.float64)

    def fail() -> BVHError:
        return _locate_data_error(text[start:], first_line, n_frames, n_ch, path)

    row, pos, end = 0, start, len(text)
    while pos < end:
        stop = min(pos + _CHUNK_CHARS, end)
        if stop < end:
            nl = text.find("\n", stop)
            stop = end if nl < 0 else nl + 1
        lines = [ln for ln in text[pos:stop].split("\n") if ln.strip()]
        pos = stop
        if not lines:
            continue
        if row + len(lines) > n_frames:
            raise fail()
        try:
            block = np.loadtxt(lines, dtype=np.float64, comments=None, ndmin=2)
        except ValueError:
            raise fail() from None
        if block.shape[1] != n_ch or not np.isfinite(block).all() or (np.abs(block) > MAX_ABS_VALUE).any():
            raise fail()
        motion[row: row + len(block)] = block
        row += len(block)
    if row != n_frames:
        raise fail()
    return motion


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------
def matrix_to_euler_deg(local_rot: np.ndarray, order: str) -> np.ndarray:
    """[..., 3, 3] -> Euler angles in degrees [..., 3] for BVH channel order `order` (e.g. "ZXY").

    Uses scipy's intrinsic (upper-case) convention, which equals the BVH channel convention
    R = R_order[0] @ R_order[1] @ R_order[2]. Near gimbal lock the third angle is set to zero.
    """
    import warnings

    from scipy.spatial.transform import Rotation

    shape = local_rot.shape[:-2]
    flat = np.asarray(local_rot, dtype=np.float64).reshape(-1, 3, 3)
    if flat.shape[0] == 0:
        return np.zeros(shape + (3,))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "Gimbal lock detected"
        e = Rotation.from_matrix(flat).as_euler(order.upper(), degrees=True)
    return e.reshape(shape + (3,))


def _fmt3(v: np.ndarray) -> str:
    """Three numbers with %.6f, without '-0.000000'."""
    v = np.where(np.abs(v) < 5e-7, 0.0, v)
    return f"{v[0]:.6f} {v[1]:.6f} {v[2]:.6f}"


def _check_name(name: str) -> None:
    if not name or any(ch.isspace() for ch in name) or "{" in name or "}" in name:
        raise ValueError(f"joint name {name!r} cannot be written to BVH (empty, whitespace or braces)")


def write_bvh(
    path: str | Path,
    names: Sequence[str],
    parents: Sequence[int],
    offsets: np.ndarray,
    local_rot: np.ndarray,
    root_pos: np.ndarray,
    fps: float,
    order: str = "ZXY",
    end_sites: dict[int, np.ndarray] | None = None,
) -> None:
    """Write a BVH that Blender and MotionBuilder import.

    names [J], parents [J] (parents[0] == -1, parents[j] < j), offsets [J, 3] (cm, rest offsets in the
    parent frame), local_rot [T, J, 3, 3], root_pos [T, 3] (absolute root translation, written to the
    root's position channels), fps (frames per second). The root gets 6 channels
    (Xposition Yposition Zposition + rotations in `order`), every other joint 3 rotation channels.
    Joints are written depth-first (children in index order), which is the file order a reader sees;
    for a topologically sorted depth-first input (every BVH read by read_bvh) that is the same order.
    Leaves get an End Site: `end_sites[j]` if given, else half the leaf's own offset (a visible bone
    tip for Blender; [0, 1, 0] for zero-offset leaves). Atomic (temp file + os.replace); gzip if the
    suffix is .gz. Rotations are written with %.6f degrees, positions %.6f cm (round trip < 1e-4 cm).
    """
    path = Path(path)
    order = order.upper()
    if len(order) != 3 or sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"BVH rotation order must be a permutation of XYZ, got {order!r}")
    names = list(names)
    parents = [int(p) for p in parents]
    J = len(names)
    offsets = np.asarray(offsets, dtype=np.float64)
    local_rot = np.asarray(local_rot, dtype=np.float64)
    root_pos = np.asarray(root_pos, dtype=np.float64)
    if J == 0 or len(parents) != J or offsets.shape != (J, 3):
        raise ValueError(f"need names [J], parents [J], offsets [J, 3]; got {J}, {len(parents)}, {offsets.shape}")
    if local_rot.ndim != 4 or local_rot.shape[1:] != (J, 3, 3):
        raise ValueError(f"local_rot must be [T, {J}, 3, 3], got {local_rot.shape}")
    T = local_rot.shape[0]
    if root_pos.shape != (T, 3):
        raise ValueError(f"root_pos must be [{T}, 3], got {root_pos.shape}")
    if parents[0] != -1 or any(not (0 <= p < j) for j, p in enumerate(parents) if j > 0):
        raise ValueError("parents must satisfy parents[0] == -1 and 0 <= parents[j] < j")
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    if len(set(names)) != J:
        raise ValueError("joint names must be unique")
    for n in names:
        _check_name(n)
    if not (np.isfinite(offsets).all() and np.isfinite(local_rot).all() and np.isfinite(root_pos).all()):
        raise ValueError("offsets, local_rot and root_pos must be finite")

    children: list[list[int]] = [[] for _ in range(J)]
    for j in range(1, J):
        children[parents[j]].append(j)
    end_sites = end_sites or {}

    lines = ["HIERARCHY"]
    file_order: list[int] = []
    rot_names = " ".join(a + "rotation" for a in order)
    # iterative depth-first walk: (joint, depth, entering?)
    stack: list[tuple[int, int, bool]] = [(0, 0, True)]
    while stack:
        j, d, enter = stack.pop()
        ind = "\t" * d
        if not enter:
            lines.append(ind + "}")
            continue
        file_order.append(j)
        lines.append(f"{ind}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        lines.append(ind + "{")
        lines.append(f"{ind}\tOFFSET {_fmt3(offsets[j])}")
        if j == 0:
            lines.append(f"{ind}\tCHANNELS 6 Xposition Yposition Zposition {rot_names}")
        else:
            lines.append(f"{ind}\tCHANNELS 3 {rot_names}")
        stack.append((j, d, False))
        if not children[j]:
            e = end_sites.get(j)
            if e is None:
                e = 0.5 * offsets[j] if np.linalg.norm(offsets[j]) > 1e-6 else np.array([0.0, 1.0, 0.0])
            e = np.asarray(e, dtype=np.float64).reshape(3)
            lines += [f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {_fmt3(e)}", f"{ind}\t}}"]
        for c in reversed(children[j]):
            stack.append((c, d + 1, True))
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / fps:.8f}"]

    euler = matrix_to_euler_deg(local_rot[:, file_order], order)  # [T, J, 3]
    data = np.concatenate([root_pos, euler.reshape(T, -1)], axis=1)  # [T, 3 + 3J]
    data[np.abs(data) < 5e-7] = 0.0  # no "-0.000000"
    buf = io.StringIO()
    buf.write("\n".join(lines) + "\n")
    if T:
        np.savetxt(buf, data, fmt="%.6f", delimiter=" ")
    text = buf.getvalue()

    data = text.encode("utf-8")
    if path.suffix == ".gz":
        data = gzip.compress(data, compresslevel=6, mtime=0)
    atomic_write_bytes(path, data)
