"""A TF tree (ROS tf2's buffer, offline): static and time-stamped transforms between frames, looked up at a time.

Every edge maps a child frame into its parent (``child2parent``, ``p_parent = R p_child + t``), as a
``geometry_msgs/TransformStamped`` or ``foxglove.FrameTransform`` does. Static edges (``/tf_static``) hold at all
times; dynamic ones (``/tf``) are sampled: between two samples the translation is interpolated linearly and the
rotation by slerp (tf2 does the same); outside the sampled range a lookup within ``tolerance`` seconds of the end
takes the end sample, and anything further is an error (tf2 refuses to extrapolate too).

``lookup(target, source, t)`` is ``source2target`` at time ``t``: both frames are walked up to their common
ancestor. ``lookup(target, source, t_source, target_time=t_target, fixed_frame=F)`` is tf2's "time travel": the
source at ``t_source`` into ``F`` (a frame that does not move, e.g. ``map`` or ``odom``), then ``F`` into the target
at ``t_target``; this is how a camera image taken 20 ms after the lidar sweep is placed in the sweep's lidar frame
on a moving vehicle (nuScenes' ``cam2lidar`` is defined the same way).

Frame names are compared without a leading ``/`` (ROS 1 allowed ``/base_link``).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from nsmae.datasets.mcap.decoders import ChannelDecoder, Transform
from nsmae.errors import DataError

__all__ = ["TfTree", "slerp", "read_tf_tree"]


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions (K, 4) with weights (K,) in [0, 1] (shortest arc)."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    a = np.asarray(alpha, np.float64)[:, None]
    dot = np.sum(q0 * q1, axis=1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    near = s < 1e-9
    w0 = np.where(near, 1.0 - a, np.sin((1.0 - a) * theta) / np.where(near, 1.0, s))
    w1 = np.where(near, a, np.sin(a * theta) / np.where(near, 1.0, s))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _matrix(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """4x4 of a translation and a unit ``(x, y, z, w)`` quaternion (the scalar form of quaternion_to_rotmat)."""
    x, y, z, w = (float(v) for v in q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), t[0]],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), t[1]],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), t[2]],
        [0.0, 0.0, 0.0, 1.0]])


class _Edge:
    __slots__ = ("parent", "static", "stamps", "t", "q", "topics", "mat")

    def __init__(self, parent: str, static: bool):
        self.parent, self.static = parent, static
        self.mat: np.ndarray | None = None  # a static edge's matrix
        self.stamps: np.ndarray | list = []
        self.t: np.ndarray | list = []
        self.q: np.ndarray | list = []
        self.topics: set[str] = set()


class TfTree:
    """Transforms between frames from TF messages.

    Args:
        tolerance: seconds a lookup may fall outside a dynamic edge's sampled range and still take its end sample.
        name: what the tree belongs to (the file), for error messages.
    """

    def __init__(self, tolerance: float = 0.05, name: str = "TF tree"):
        self.tolerance_ns = int(round(float(tolerance) * 1e9))
        self.name = name
        self._edges: dict[str, _Edge] = {}
        self._final = True

    # ------------------------------------------------------------------------------------------ building
    def add(self, transforms: Iterable[Transform], static: bool, topic: str = "") -> None:
        """Add transforms (from a static topic such as ``/tf_static`` when ``static``)."""
        for tf in transforms:
            if not tf.parent or not tf.child:
                raise DataError(f"{self.name}: a transform on {topic or 'a TF topic'} has an empty frame name "
                                f"(parent {tf.parent!r}, child {tf.child!r})")
            if tf.parent == tf.child:
                raise DataError(f"{self.name}: a transform on {topic} maps frame {tf.child!r} into itself")
            q = np.asarray(tf.rotation, np.float64)
            norm = float(np.linalg.norm(q))
            if not np.isfinite(norm) or norm < 1e-6 or not np.isfinite(tf.translation).all():
                raise DataError(f"{self.name}: the transform {tf.parent!r} -> {tf.child!r} on {topic} at "
                                f"{tf.stamp_ns / 1e9:.6f} s is invalid (rotation {q.tolist()}, translation "
                                f"{np.asarray(tf.translation).tolist()})")
            e = self._edges.get(tf.child)
            if e is None:
                e = self._edges[tf.child] = _Edge(tf.parent, static)
            elif e.parent != tf.parent:
                raise DataError(f"{self.name}: frame {tf.child!r} has two parents, {e.parent!r} and {tf.parent!r} "
                                f"({topic}); a TF tree gives each frame one parent")
            elif e.static != static:
                raise DataError(f"{self.name}: the transform {tf.parent!r} -> {tf.child!r} is published both on a "
                                f"static and a dynamic TF topic ({sorted(e.topics | {topic})})")
            if isinstance(e.stamps, np.ndarray):
                e.stamps, e.t, e.q = list(e.stamps), list(e.t), list(e.q)
            e.stamps.append(int(tf.stamp_ns))
            e.t.append(np.asarray(tf.translation, np.float64))
            e.q.append(q / norm)
            e.topics.add(topic)
        self._final = False

    def _finalize(self) -> None:
        if self._final:
            return
        for e in self._edges.values():
            stamps = np.asarray(e.stamps, np.int64)
            t = np.asarray(e.t, np.float64).reshape(-1, 3)
            q = np.asarray(e.q, np.float64).reshape(-1, 4)
            if e.static:  # latched: the last one published wins
                stamps, t, q = stamps[-1:], t[-1:], q[-1:]
            else:
                order = np.argsort(stamps, kind="stable")
                stamps, t, q = stamps[order], t[order], q[order]
                keep = np.append(stamps[1:] != stamps[:-1], True)  # one sample per stamp: the last
                stamps, t, q = stamps[keep], t[keep], q[keep]
            e.stamps, e.t, e.q = stamps, t, q
            e.mat = _matrix(t[0], q[0]) if e.static else None
        self._final = True

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The tree as flat arrays (for the index cache): ``child``, ``parent``, ``static``, ``stamp``, ``t``, ``q``."""
        self._finalize()
        rows = [(c, e) for c, e in self._edges.items()]
        n = [len(e.stamps) for _, e in rows]
        return {
            "child": np.array([c for c, e in rows for _ in range(len(e.stamps))], dtype=str),
            "parent": np.array([e.parent for _, e in rows for _ in range(len(e.stamps))], dtype=str),
            "static": np.repeat(np.array([e.static for _, e in rows], bool), n),
            "stamp": np.concatenate([e.stamps for _, e in rows]) if rows else np.zeros(0, np.int64),
            "t": np.concatenate([e.t for _, e in rows]) if rows else np.zeros((0, 3)),
            "q": np.concatenate([e.q for _, e in rows]) if rows else np.zeros((0, 4)),
            "topic": np.array([",".join(sorted(e.topics)) for _, e in rows for _ in range(len(e.stamps))], dtype=str),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], tolerance: float = 0.05, name: str = "TF tree") -> TfTree:
        """Rebuild a tree saved with :meth:`to_arrays`."""
        tree = cls(tolerance, name)
        for i in range(len(arrays["child"])):
            child, parent = str(arrays["child"][i]), str(arrays["parent"][i])
            e = tree._edges.get(child)
            if e is None:
                e = tree._edges[child] = _Edge(parent, bool(arrays["static"][i]))
                e.topics = set(str(arrays["topic"][i]).split(",")) - {""}
            e.stamps.append(int(arrays["stamp"][i]))
            e.t.append(arrays["t"][i])
            e.q.append(arrays["q"][i])
        tree._final = False
        tree._finalize()
        return tree

    # ------------------------------------------------------------------------------------------ queries
    def frames(self) -> list[str]:
        """Every frame named by a transform, sorted."""
        return sorted(set(self._edges) | {e.parent for e in self._edges.values()})

    def __contains__(self, frame: str) -> bool:
        frame = frame.lstrip("/")
        return frame in self._edges or any(e.parent == frame for e in self._edges.values())

    def _chain(self, frame: str) -> list[str]:
        chain, seen = [frame], {frame}
        while chain[-1] in self._edges:
            p = self._edges[chain[-1]].parent
            if p in seen:
                raise DataError(f"{self.name}: the TF tree has a cycle through {sorted(seen)}")
            chain.append(p)
            seen.add(p)
        return chain

    def static_parent(self, frame: str) -> tuple[str, np.ndarray] | None:
        """``(parent, frame -> parent 4x4)`` when ``frame`` hangs under its parent by a static transform, else None."""
        e = self._edges.get(frame.lstrip("/"))
        if e is None or not e.static:
            return None
        self._finalize()
        return e.parent, e.mat.copy()

    def root(self, frame: str) -> str:
        """The top of ``frame``'s tree."""
        return self._chain(frame.lstrip("/"))[-1]

    def check_frame(self, frame: str, what: str = "frame") -> None:
        """Raise DataError naming ``frame`` and listing the frames that exist when it is not in the tree."""
        if frame.lstrip("/") not in self:
            raise DataError(f"{self.name}: {what} {frame!r} is not in the TF tree; frames there: "
                            f"{self.frames() or '(none: no TF messages)'}")

    def can_transform(self, target: str, source: str) -> bool:
        """Whether a path links the two frames (at some time)."""
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return True
        if target not in self or source not in self:
            return False
        return self.root(target) == self.root(source)

    def check_path(self, target: str, source: str, what: str = "") -> None:
        """Raise DataError naming both frames when no path links them (or either is missing)."""
        target, source = target.lstrip("/"), source.lstrip("/")
        if target == source:
            return
        for f in (source, target):
            self.check_frame(f, f"frame {what}".strip() if what else "frame")
        rs, rt = self.root(source), self.root(target)
        if rs != rt:
            raise DataError(f"{self.name}: no TF path between {source!r} and {target!r}{f' ({what})' if what else ''}"
                            f": {source!r} is in the tree rooted at {rs!r}, {target!r} in the tree rooted at {rt!r}")

    def _edge_matrix(self, child: str, t_ns: int) -> np.ndarray:
        self._finalize()
        e = self._edges[child]
        if e.static:
            return e.mat
        st = e.stamps
        lo, hi = int(st[0]), int(st[-1])
        if t_ns <= lo or t_ns >= hi:
            if lo - self.tolerance_ns <= t_ns <= hi + self.tolerance_ns:
                i = 0 if t_ns <= lo else len(st) - 1
                return _matrix(e.t[i], e.q[i])
            raise DataError(
                f"{self.name}: no transform {e.parent!r} -> {child!r} at t = {t_ns / 1e9:.6f} s: "
                f"{'/'.join(sorted(e.topics)) or 'TF'} has it from {lo / 1e9:.6f} to {hi / 1e9:.6f} s ({len(st)} "
                f"samples) and the lookup is {min(abs(t_ns - lo), abs(t_ns - hi)) / 1e9:.3f} s outside "
                f"(tf_tolerance {self.tolerance_ns / 1e9:g} s)")
        j = int(np.searchsorted(st, t_ns, side="right"))
        a = (t_ns - int(st[j - 1])) / float(int(st[j]) - int(st[j - 1]))
        t = (1.0 - a) * e.t[j - 1] + a * e.t[j]
        q = slerp(e.q[j - 1][None], e.q[j][None], np.array([a]))[0]
        return _matrix(t, q)

    def _to_ancestor(self, frame: str, ancestor: str, t_ns: int) -> np.ndarray:
        m = np.eye(4)
        f = frame
        while f != ancestor:
            m = self._edge_matrix(f, t_ns) @ m
            f = self._edges[f].parent
        return m

    def lookup(self, target: str, source: str, time_ns: int, target_time_ns: int | None = None,
               fixed_frame: str | None = None) -> np.ndarray:
        """``source2target`` (4, 4) float64 at ``time_ns``; with ``target_time_ns`` and ``fixed_frame``: the source at
        ``time_ns`` through the fixed frame into the target at ``target_time_ns``.

        Raises:
            DataError naming the frames for a missing frame, no path, or a time outside the transforms.
        """
        target, source = target.lstrip("/"), source.lstrip("/")
        if target_time_ns is not None and fixed_frame is not None and target_time_ns != time_ns:
            fixed = fixed_frame.lstrip("/")
            src2fixed = self.lookup(fixed, source, time_ns)
            tgt2fixed = self.lookup(fixed, target, target_time_ns)
            return np.linalg.inv(tgt2fixed) @ src2fixed
        if target == source:
            return np.eye(4)
        self.check_path(target, source)
        cs, ct = self._chain(source), self._chain(target)
        in_t = set(ct)
        common = next(f for f in cs if f in in_t)
        s2c = self._to_ancestor(source, common, int(time_ns))
        t2c = self._to_ancestor(target, common, int(time_ns))
        return np.linalg.inv(t2c) @ s2c

    def describe(self) -> str:
        """The tree as indented text: each frame under its parent, static or with its sample count, rate and span."""
        self._finalize()
        children: dict[str, list[str]] = {}
        for c, e in self._edges.items():
            children.setdefault(e.parent, []).append(c)
        roots = sorted({self.root(f) for f in self.frames()})
        lines: list[str] = []

        def walk(frame: str, prefix: str, last: bool, top: bool) -> None:
            label = frame
            e = self._edges.get(frame)
            if e is not None:
                if e.static:
                    label += f"  [static, {'/'.join(sorted(e.topics))}]"
                else:
                    n, span = len(e.stamps), (int(e.stamps[-1]) - int(e.stamps[0])) / 1e9
                    rate = f", {(n - 1) / span:.1f} Hz" if span > 0 else ""
                    label += (f"  [{'/'.join(sorted(e.topics))}: {n} samples{rate}, "
                              f"{int(e.stamps[0]) / 1e9:.3f}..{int(e.stamps[-1]) / 1e9:.3f} s]")
            lines.append(label if top else f"{prefix}{'└── ' if last else '├── '}{label}")
            kids = sorted(children.get(frame, []))
            for i, k in enumerate(kids):
                walk(k, prefix if top else prefix + ("    " if last else "│   "), i == len(kids) - 1, False)

        for r in roots:
            walk(r, "", True, True)
        return "\n".join(lines) if lines else "(no TF messages)"

    def __repr__(self) -> str:
        return f"TfTree({self.name}, {len(self.frames())} frames)"


def read_tf_tree(index, dynamic_topics=None, static_topics=None, tolerance: float = 0.05) -> TfTree:
    """The TF tree of an :class:`~nsmae.datasets.mcap.reader.McapIndex` (``/tf`` and ``/tf_static`` by default,
    where present); every TF message is decoded (in file order)."""
    dyn = list(dynamic_topics) if dynamic_topics is not None else [t for t in ("/tf",) if t in index.topic_channels]
    sta = list(static_topics) if static_topics is not None else [t for t in ("/tf_static",)
                                                                  if t in index.topic_channels]
    tree = TfTree(tolerance, name=str(index.path))
    want, decs = {}, {}
    for topics, static in ((dyn, False), (sta, True)):
        for t in topics:
            if t not in index.topic_channels:
                raise DataError(f"{index.path}: TF topic {t!r} is not in the file; its topics: "
                                f"{sorted(index.topic_channels)}")
            for cid in index.topic_channels[t]:
                schema, ch = index.schema_of(cid, is_channel=True)
                decs[cid] = ChannelDecoder(schema, ch, f"{index.path}: topic {t!r}")
            for p in index.topic_positions(t).tolist():
                want[p] = (t, static)
    for p, data in index.read_many(want):
        t, static = want[p]
        tree.add(decs[int(index.msg_channel[p])].transforms(data), static=static, topic=t)
    return tree
