"""Marker sets: the named markers a subject wears, their rigid segments and joint links, and learning them.

Owns `MarkerSet` (marker names; `Segment`s, groups of markers that move rigidly together, with their mean shape,
typical pairwise distances and spread; optional `JointLink`s between segments; the pairwise distance statistics
of every marker pair), the versioned JSON file (`format: "mvcap-markerset"`, `schema_version` 1; `load_markerset`
and `save_markerset`, whose errors name the file and the field) and `learn_markerset`, which finds the segments in
a labelled take by clustering the markers whose pairwise distances stay near-constant (complete linkage on the
distances' standard deviation), leaving out the samples where a label sat on another marker (`pair_statistics`).
NOT here: labelling fused tracks with a set (`fusion.labeling`), reading take files (`cli.commands.markerset`
through `mvcap.world` and `appliance.recording`).

File layout (mm): `markers` [names], `up_axis`, `pairs` {`distance_mm`, `spread_mm`}: (M, M) mean and SD of each
pair's distance over the frames where both are seen (null: never together), `segments` [{`name`, `markers`,
`template_mm` (k, 3) Procrustes mean shape around its centroid, `distance_mm`, `spread_mm` (k, k), `up_local`
(3,), `up_spread_deg`}], `joints`
[{`segments` [a, b], `markers` [ma, mb] (the most stable pair between the two), `distance_mm`, `spread_mm`}].
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mvcap.errors import DataFileError
from mvcap.geometry import kabsch

FloatArray = NDArray[np.float64]

MARKERSET_FORMAT = "mvcap-markerset"
MARKERSET_SCHEMA_VERSION = 1
DEFAULT_SEGMENT_SD_MM = (
    6.0  # pairs whose distance varies less than this (SD) over the take are one rigid group
)
DEFAULT_JOINT_SD_MM = 25.0  # the most stable pair between two segments links them when its SD is below this
NEIGHBOURS = 5  # partners kept per marker for its neighbourhood
NEIGHBOUR_SD_MM = 15.0  # partners vary less than this (distance SD) over the take
NEIGHBOUR_PER_MM = 0.03  # ranking partners: SD + this × distance
MIN_TOGETHER = 0.5  # a pair seen together in fewer than this share of the frames is not measured
OUTLIER_SD = 4.0  # a pair's distance this many robust SDs off its median is a mislabelled sample ...
OUTLIER_MIN_MM = 10.0  # ... and at least this far off
OUTLIER_SHARE = 0.1  # ... when such samples are at most this share of the pair's (more: the pair varies)
OUTLIER_STEP_MM = 15.0  # a pair's distance stepping this much in one frame: a label moved to another marker


@dataclass(frozen=True, eq=False)
class Segment:
    """Markers moving rigidly together: `template_mm` (k, 3) their mean shape around its centroid (a proper
    shape: mirror images differ), `distance_mm` / `spread_mm` (k, k) mean and SD of their pairwise distances;
    `up_local` (3,) the world's up in the template's frame, mean over the take, and `up_spread_deg` how much it
    varied (NaN: unknown), which tells a planar segment from its mirror image while the subject stays upright."""

    name: str
    markers: tuple[str, ...]
    template_mm: FloatArray
    distance_mm: FloatArray
    spread_mm: FloatArray
    up_local: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    up_spread_deg: float = math.nan


@dataclass(frozen=True)
class JointLink:
    """Two segments linked by a joint: the most stable marker pair between them and its distance statistics."""

    segments: tuple[str, str]
    markers: tuple[str, str]
    distance_mm: float
    spread_mm: float


@dataclass(frozen=True, eq=False)
class Neighbourhood:
    """A marker and its most stable partners (`partners`, any segment): their mean shape `template_mm`
    (1 + K, 3), the marker first, which predicts where the marker is from 3 or more of its partners."""

    marker: str
    partners: tuple[str, ...]
    template_mm: FloatArray


@dataclass(frozen=True, eq=False)
class MarkerSet:
    """A marker set: names (M), segments, joint links and (M, M) pair statistics, NaN = never seen together."""

    name: str
    markers: tuple[str, ...]
    segments: tuple[Segment, ...]
    distance_mm: FloatArray
    spread_mm: FloatArray
    joints: tuple[JointLink, ...] = ()
    up_axis: str = "z"
    meta: dict[str, Any] = field(default_factory=dict)
    neighbourhoods: tuple[Neighbourhood, ...] = ()

    def index(self, name: str) -> int:
        return self.markers.index(name)


# --- learning ---------------------------------------------------------------------------------------------


def pair_statistics(positions_mm: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Mean, SD and co-presence share (each (M, M)) of every pair's distance over frames (F, M, 3), NaN gaps.

    Robust to mislabelled samples (a vendor's label on another marker for some frames): a stretch of a pair's
    distances, begun at a gap or a one-frame step, whose mean lies further than `OUTLIER_SD` robust SDs
    (1.4826 × MAD, at least `OUTLIER_MIN_MM`) from their median is left out of its mean and SD, when such
    stretches hold at most `OUTLIER_SHARE` of its samples (more: the pair varies) and the pair is near-rigid
    (robust SD under `NEIGHBOUR_SD_MM`: only then does a label on another marker stand out from motion)."""
    f_count, m, _ = positions_mm.shape
    seen = np.all(np.isfinite(positions_mm), axis=2)  # (F, M)
    p = np.where(seen[..., None], positions_mm, 0.0)
    mean = np.full((m, m), np.nan)
    sd = np.full((m, m), np.nan)
    together = (seen.T.astype(np.float64) @ seen.astype(np.float64)) / max(f_count, 1)
    for i in range(m):
        d = np.linalg.norm(p[:, i : i + 1, :] - p, axis=2)  # (F, M)
        ok = seen[:, i : i + 1] & seen
        ok &= _inliers(np.where(ok, d, np.nan))
        cnt = ok.sum(axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mu = np.where(ok, d, 0.0).sum(axis=0) / cnt
            var = np.where(ok, (d - mu) ** 2, 0.0).sum(axis=0) / np.maximum(cnt - 1, 1)
        good = cnt >= 2
        mean[i, good], sd[i, good] = mu[good], np.sqrt(var[good])
    np.fill_diagonal(mean, 0.0)
    np.fill_diagonal(sd, 0.0)
    return mean, sd, together


def _inliers(d: FloatArray) -> NDArray[np.bool_]:
    """Per column of distances (F, P), NaN unseen: the samples kept (see `pair_statistics`). The series is cut
    into stretches at gaps and at one-frame steps over `OUTLIER_STEP_MM`; a stretch whose mean lies off the
    median is a label on another marker (a vendor's label jumps there and back). A marker moving smoothly
    changes a distance without such a step, so a pair's genuine variation is kept, however rare."""
    f_count, p_count = d.shape
    seen = np.isfinite(d)
    if not seen.any():
        return seen
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: never seen together
        med = np.nanmedian(d, axis=0)
        robust_sd = 1.4826 * np.nanmedian(np.abs(d - med), axis=0)
    step = np.abs(np.diff(d, axis=0))
    start = seen.copy()
    start[1:] &= ~seen[:-1] | ~(step <= OUTLIER_STEP_MM)
    piece = np.cumsum(start, axis=0) + (f_count + 1) * np.arange(p_count)  # stretch ids, unique per column
    flat, w = piece[seen], d[seen]
    total = np.bincount(flat, weights=w, minlength=(f_count + 1) * p_count)
    count = np.maximum(np.bincount(flat, minlength=(f_count + 1) * p_count), 1)
    off = np.abs(total / count - np.repeat(med, f_count + 1)) > np.repeat(
        np.maximum(OUTLIER_SD * robust_sd, OUTLIER_MIN_MM), f_count + 1
    )
    far = seen & off[piece]
    trim = (far.sum(axis=0) <= OUTLIER_SHARE * seen.sum(axis=0)) & (robust_sd < NEIGHBOUR_SD_MM)
    out = seen.copy()
    out[:, trim] &= ~far[:, trim]
    return out


def _clean_frames(
    positions_mm: FloatArray, group: list[int], mean: FloatArray, sd: FloatArray
) -> NDArray[np.bool_]:
    """Frames (F,) where every marker of `group` is seen and every pair of them lies within the outlier bound
    of its (robust) mean: the frames a mean shape is learned from, mislabelled ones left out."""
    x = positions_mm[:, group]  # (F, k, 3)
    ok = np.all(np.isfinite(x), axis=(1, 2))
    d = np.linalg.norm(x[:, :, None, :] - x[:, None, :, :], axis=3)  # (F, k, k)
    ix = np.ix_(group, group)
    bound = np.maximum(OUTLIER_SD * np.nan_to_num(sd[ix], nan=np.inf), OUTLIER_MIN_MM)
    with np.errstate(invalid="ignore"):
        off = np.abs(d - mean[ix]) > bound
    return np.asarray(ok & ~np.any(off, axis=(1, 2)))


def _template(frames_mm: FloatArray, up: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Generalised Procrustes mean (k, 3) of a segment's frames (G, k, 3), proper rotations only; with the
    world's `up` (3,) seen in the template frame: its mean direction (3,) and mean angle from it (deg)."""
    ref = frames_mm[0] - frames_mm[0].mean(axis=0)
    for _ in range(3):
        aligned = np.empty_like(frames_mm)
        for g, x in enumerate(frames_mm):
            r, t, _s = kabsch(x, ref)
            aligned[g] = x @ r.T + t
        ref = aligned.mean(axis=0)
        ref = ref - ref.mean(axis=0)
    ups = np.array([kabsch(x, ref)[0] @ up for x in frames_mm])  # up rotated into the template frame
    mean_up = ups.mean(axis=0)
    mean_up /= max(float(np.linalg.norm(mean_up)), 1e-12)
    spread = float(np.degrees(np.arccos(np.clip(ups @ mean_up, -1.0, 1.0))).mean())
    return np.asarray(ref), mean_up, spread


def _clusters(sd: FloatArray, together: FloatArray, threshold_mm: float) -> list[list[int]]:
    """Complete-linkage clusters of markers: every pair inside a cluster has a distance SD below threshold."""
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    m = sd.shape[0]
    if m < 2:
        return []
    cost = np.where(np.isfinite(sd) & (together >= MIN_TOGETHER), sd, 1e6)
    cost = np.minimum(cost, cost.T)
    np.fill_diagonal(cost, 0.0)
    ids = fcluster(
        linkage(squareform(cost, checks=False), method="complete"), t=threshold_mm, criterion="distance"
    )
    groups: dict[int, list[int]] = {}
    for i, c in enumerate(ids.tolist()):
        groups.setdefault(int(c), []).append(i)
    return sorted((g for g in groups.values() if len(g) >= 2), key=lambda g: g[0])


def learn_markerset(
    positions_mm: FloatArray,
    labels: tuple[str, ...] | list[str],
    *,
    name: str = "markerset",
    up_axis: str = "z",
    segment_sd_mm: float = DEFAULT_SEGMENT_SD_MM,
    joint_sd_mm: float = DEFAULT_JOINT_SD_MM,
    meta: dict[str, Any] | None = None,
) -> MarkerSet:
    """Learn a marker set from a labelled take, positions (F, M, 3) mm with NaN gaps and their M labels.

    Segments: complete-linkage clusters of the pair-distance SD (`segment_sd_mm`); each keeps its Procrustes
    mean shape. Joints: for two segments, the pair of markers between them with the smallest distance SD, when
    below `joint_sd_mm`. Markers in no segment still carry their pair statistics. Mislabelled samples are left
    out of the distances and the mean shapes (`pair_statistics`, `_clean_frames`): a vendor's label on another
    marker for some frames must not break a segment apart."""
    labels = tuple(str(s) for s in labels)
    if positions_mm.ndim != 3 or positions_mm.shape[1:] != (len(labels), 3):
        raise ValueError(f"positions (F, M, 3) must match the {len(labels)} labels, got {positions_mm.shape}")
    if len(set(labels)) != len(labels):
        raise ValueError("marker labels must be unique")
    mean, sd, together = pair_statistics(positions_mm)
    unmeasured = together < MIN_TOGETHER
    np.fill_diagonal(unmeasured, False)
    mean[unmeasured], sd[unmeasured] = np.nan, np.nan
    segments: list[Segment] = []
    for group in _clusters(sd, together, segment_sd_mm):
        full = _clean_frames(positions_mm, group, mean, sd)
        if not full.any():
            continue
        up = np.eye(3)[{"x": 0, "y": 1, "z": 2}.get(up_axis, 2)]
        template, up_local, up_spread = _template(positions_mm[full][:, group], up)
        segments.append(
            Segment(
                name=f"S{len(segments) + 1}_{labels[group[0]]}",
                markers=tuple(labels[i] for i in group),
                template_mm=template,
                distance_mm=mean[np.ix_(group, group)].copy(),
                spread_mm=sd[np.ix_(group, group)].copy(),
                up_local=up_local,
                up_spread_deg=up_spread,
            )
        )
    joints = _joints(segments, labels, mean, sd, joint_sd_mm)
    hoods = _neighbourhoods(positions_mm, labels, mean, sd)
    return MarkerSet(name, labels, tuple(segments), mean, sd, joints, up_axis, dict(meta or {}), hoods)


def _neighbourhoods(
    positions_mm: FloatArray, labels: tuple[str, ...], mean: FloatArray, sd: FloatArray
) -> tuple[Neighbourhood, ...]:
    out: list[Neighbourhood] = []
    up = np.array([0.0, 0.0, 1.0])
    for i in range(len(labels)):
        # Stable and near: the SD, plus a share of the distance (a still take makes far pairs look stable too).
        rank = np.where(np.isfinite(sd[i]), sd[i] + NEIGHBOUR_PER_MM * mean[i], np.inf)
        order = [int(j) for j in np.argsort(rank) if j != i]
        partners = [j for j in order if np.isfinite(sd[i, j]) and sd[i, j] < NEIGHBOUR_SD_MM][:NEIGHBOURS]
        if len(partners) < 3:
            continue
        group = [i, *partners]
        full = _clean_frames(positions_mm, group, mean, sd)
        if full.sum() < 2:
            continue
        template, _up, _spread = _template(positions_mm[full][:, group], up)
        out.append(Neighbourhood(labels[i], tuple(labels[j] for j in partners), template))
    return tuple(out)


def _joints(
    segments: list[Segment], labels: tuple[str, ...], mean: FloatArray, sd: FloatArray, limit_mm: float
) -> tuple[JointLink, ...]:
    out: list[JointLink] = []
    for a in range(len(segments)):
        for b in range(a + 1, len(segments)):
            ia = [labels.index(n) for n in segments[a].markers]
            ib = [labels.index(n) for n in segments[b].markers]
            block = sd[np.ix_(ia, ib)]
            if not np.isfinite(block).any():
                continue
            i, j = np.unravel_index(np.nanargmin(block), block.shape)
            if block[i, j] < limit_mm:
                out.append(
                    JointLink(
                        (segments[a].name, segments[b].name),
                        (labels[ia[i]], labels[ib[j]]),
                        float(mean[ia[i], ib[j]]),
                        float(block[i, j]),
                    )
                )
    return tuple(out)


# --- the file ---------------------------------------------------------------------------------------------


def _matrix_out(a: FloatArray) -> list[list[float | None]]:
    return [[None if not math.isfinite(v) else round(float(v), 3) for v in row] for row in a.tolist()]


def markerset_to_dict(ms: MarkerSet) -> dict[str, Any]:
    return {
        "format": MARKERSET_FORMAT,
        "schema_version": MARKERSET_SCHEMA_VERSION,
        "name": ms.name,
        "units": "mm",
        "up_axis": ms.up_axis,
        "markers": list(ms.markers),
        "pairs": {"distance_mm": _matrix_out(ms.distance_mm), "spread_mm": _matrix_out(ms.spread_mm)},
        "segments": [
            {
                "name": s.name,
                "markers": list(s.markers),
                "template_mm": np.round(s.template_mm, 3).tolist(),
                "distance_mm": _matrix_out(s.distance_mm),
                "spread_mm": _matrix_out(s.spread_mm),
                "up_local": _matrix_out(s.up_local[None])[0],
                "up_spread_deg": None if not math.isfinite(s.up_spread_deg) else round(s.up_spread_deg, 2),
            }
            for s in ms.segments
        ],
        "joints": [
            {
                "segments": list(j.segments),
                "markers": list(j.markers),
                "distance_mm": round(j.distance_mm, 3),
                "spread_mm": round(j.spread_mm, 3),
            }
            for j in ms.joints
        ],
        "neighbourhoods": [
            {
                "marker": h.marker,
                "partners": list(h.partners),
                "template_mm": np.round(h.template_mm, 3).tolist(),
            }
            for h in ms.neighbourhoods
        ],
        "meta": ms.meta,
    }


class _Reader:
    """Field access that names the file and the field in every error."""

    def __init__(self, source: str | Path) -> None:
        self.source = source

    def fail(self, where: str, problem: str) -> DataFileError:
        return DataFileError(self.source, f"{where}: {problem}")

    def get(self, obj: Any, key: str, where: str) -> Any:
        if not isinstance(obj, dict) or key not in obj:
            raise self.fail(where, f"missing field {key!r}")
        return obj[key]

    def names(self, value: Any, where: str) -> tuple[str, ...]:
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise self.fail(where, "must be a list of non-empty names")
        if len(set(value)) != len(value):
            raise self.fail(where, "names must be unique")
        return tuple(value)

    def matrix(self, value: Any, shape: tuple[int, ...], where: str, distances: bool = False) -> FloatArray:
        try:
            a = np.array(
                [[math.nan if v is None else float(v) for v in row] for row in value], dtype=np.float64
            ).reshape(shape)
        except (TypeError, ValueError) as err:
            raise self.fail(where, f"must be a {shape} array of numbers (null = unknown)") from err
        if distances and np.any(a[np.isfinite(a)] < 0):
            raise self.fail(where, "distances and spreads cannot be negative")
        return a


def markerset_from_dict(data: Any, source: str | Path = "markerset") -> MarkerSet:
    """Validate and build a marker set; every error names the file and the field."""
    rd = _Reader(source)
    if not isinstance(data, dict):
        raise rd.fail("top level", "must be a JSON object")
    if data.get("format") != MARKERSET_FORMAT:
        raise rd.fail("format", f"is {data.get('format')!r}, expected {MARKERSET_FORMAT!r}")
    version = data.get("schema_version")
    if version != MARKERSET_SCHEMA_VERSION:
        raise rd.fail("schema_version", f"{version!r} is not supported (this mvcap reads 1)")
    if data.get("units", "mm") != "mm":
        raise rd.fail("units", f"must be 'mm', got {data.get('units')!r}")
    up = data.get("up_axis", "z")
    if up not in ("x", "y", "z"):
        raise rd.fail("up_axis", f"must be x, y or z, got {up!r}")
    markers = rd.names(rd.get(data, "markers", "top level"), "markers")
    m = len(markers)
    pairs = rd.get(data, "pairs", "top level")
    distance = rd.matrix(rd.get(pairs, "distance_mm", "pairs"), (m, m), "pairs.distance_mm", True)
    spread = rd.matrix(rd.get(pairs, "spread_mm", "pairs"), (m, m), "pairs.spread_mm", True)
    segments_raw = data.get("segments", [])
    if not isinstance(segments_raw, list):
        raise rd.fail("segments", "must be a list")
    segments = [_segment(rd, s, i, markers) for i, s in enumerate(segments_raw)]
    used = [n for s in segments for n in s.markers]
    if len(set(used)) != len(used):
        raise rd.fail("segments", "a marker belongs to two segments")
    joints = _joint_links(rd, data, {s.name for s in segments}, markers)
    hoods = _hoods(rd, data, markers)
    meta = data.get("meta", {})
    name = str(data.get("name", Path(str(source)).stem))
    return MarkerSet(name, markers, tuple(segments), distance, spread, joints, up, dict(meta or {}), hoods)


def _joint_links(
    rd: _Reader, data: Any, seg_names: set[str], markers: tuple[str, ...]
) -> tuple[JointLink, ...]:
    joints = []
    for i, j in enumerate(data.get("joints", []) or []):
        where = f"joints[{i}]"
        pair = rd.names(rd.get(j, "segments", where), f"{where}.segments")
        via = rd.names(rd.get(j, "markers", where), f"{where}.markers")
        if len(pair) != 2 or not set(pair) <= seg_names:
            raise rd.fail(f"{where}.segments", f"must name two of the segments {sorted(seg_names)}")
        if len(via) != 2 or not set(via) <= set(markers):
            raise rd.fail(f"{where}.markers", "must name two of the markers")
        try:
            d_mm, s_mm = float(rd.get(j, "distance_mm", where)), float(rd.get(j, "spread_mm", where))
        except (TypeError, ValueError) as err:
            raise rd.fail(where, "distance_mm and spread_mm must be numbers") from err
        joints.append(JointLink((pair[0], pair[1]), (via[0], via[1]), d_mm, s_mm))
    return tuple(joints)


def _hoods(rd: _Reader, data: Any, markers: tuple[str, ...]) -> tuple[Neighbourhood, ...]:
    hoods = []
    for i, h in enumerate(data.get("neighbourhoods", []) or []):
        where = f"neighbourhoods[{i}]"
        marker = rd.get(h, "marker", where)
        partners = rd.names(rd.get(h, "partners", where), f"{where}.partners")
        if marker not in markers or not set(partners) <= set(markers) or len(partners) < 3:
            raise rd.fail(where, "must name one of the markers and 3 or more others as partners")
        shape = (1 + len(partners), 3)
        hoods.append(
            Neighbourhood(marker, partners, rd.matrix(rd.get(h, "template_mm", where), shape, where))
        )
    return tuple(hoods)


def _segment(rd: _Reader, s: Any, i: int, markers: tuple[str, ...]) -> Segment:
    where = f"segments[{i}]"
    name = rd.get(s, "name", where)
    if not isinstance(name, str) or not name:
        raise rd.fail(f"{where}.name", "must be a non-empty string")
    where = f"segment {name!r}"
    names = rd.names(rd.get(s, "markers", where), f"{where}.markers")
    unknown = [n for n in names if n not in markers]
    if unknown or len(names) < 2:
        raise rd.fail(f"{where}.markers", f"needs 2 or more of the set's markers (unknown: {unknown})")
    k = len(names)
    return Segment(
        name=name,
        markers=names,
        template_mm=rd.matrix(rd.get(s, "template_mm", where), (k, 3), f"{where}.template_mm"),
        distance_mm=rd.matrix(rd.get(s, "distance_mm", where), (k, k), f"{where}.distance_mm", True),
        spread_mm=rd.matrix(rd.get(s, "spread_mm", where), (k, k), f"{where}.spread_mm", True),
        up_local=rd.matrix([s.get("up_local") or [None] * 3], (3,), f"{where}.up_local"),
        up_spread_deg=math.nan if s.get("up_spread_deg") is None else _number(rd, s, "up_spread_deg", where),
    )


def _number(rd: _Reader, obj: Any, key: str, where: str) -> float:
    try:
        return float(obj[key])
    except (TypeError, ValueError) as err:
        raise rd.fail(f"{where}.{key}", f"must be a number, got {obj[key]!r}") from err


def load_markerset(path: str | Path) -> MarkerSet:
    """Read a marker-set JSON file (`DataFileError` names the file and the field)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise DataFileError(p, f"cannot be read ({err.strerror})") from err
    except json.JSONDecodeError as err:
        raise DataFileError(p, f"is not JSON (line {err.lineno}: {err.msg})") from err
    return markerset_from_dict(data, p)


def save_markerset(ms: MarkerSet, path: str | Path) -> None:
    p = Path(path)
    p.write_text(json.dumps(markerset_to_dict(ms), indent=1) + "\n", encoding="utf-8")
