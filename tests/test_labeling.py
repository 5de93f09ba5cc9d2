"""Automatic labelling of fused tracks with a marker set (issue 14): the same subject, new subjects of other
proportions, IDs that change after an occlusion, ghosts, and never a guess when two hypotheses fit alike."""

from __future__ import annotations

import json
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from appliance.recording import RecordingReader
from cli.main import main
from fusion.labeling import LabelledTracker, Labeller, LabellingConfig, LabelScore, score_labels
from fusion.markerset import MarkerSet, learn_markerset, save_markerset
from mvcap.messages import FusedFrame
from mvcap.world import get_scene

CMU = Path(__file__).parent / "data" / "c3d" / "85_02.c3d"
LEARN_FRAMES = 240  # the first 2 s at 120 Hz


@pytest.fixture(scope="module")
def cmu_set() -> MarkerSet:
    scene = get_scene(f"c3d:{CMU}")
    return learn_markerset(scene.positions_mm[:LEARN_FRAMES], scene.labels, name="cmu41")


def fused_frames(
    positions_mm: np.ndarray, seed: int = 0, first: int = 0, *, swap: bool = False
) -> list[FusedFrame]:
    """What a tracker with n unknown gives: rows in any order, 0.5 mm noise, a ghost per frame, and every 60
    frames one marker hidden for 10 frames that comes back under a new ID; `swap`: two neighbours' IDs swapped
    for 40 frames."""
    rng = np.random.default_rng(seed)
    n_frames, m, _ = positions_mm.shape
    ids = np.arange(m)
    next_id, hidden = m, np.zeros(m, dtype=int)
    out = []
    for f in range(first, n_frames):
        if f % 60 == 5:
            hidden[rng.integers(m)] = 10
        rows, pos = [], []
        for k in range(m):
            if hidden[k] > 0:
                hidden[k] -= 1
                if hidden[k] == 0:
                    ids[k], next_id = next_id, next_id + 1
                continue
            if np.all(np.isfinite(positions_mm[f, k])):
                rows.append(int(ids[k]))
                pos.append(positions_mm[f, k] + rng.normal(0.0, 0.5, 3))
        if swap and 100 <= f - first < 140 and len(rows) > 20:
            rows[3], rows[4] = rows[4], rows[3]
        rows.append(10**6)
        pos.append(positions_mm[f, rng.integers(m)] + rng.normal(0.0, 300.0, 3))  # a ghost
        order = rng.permutation(len(rows))
        n = len(rows)
        out.append(
            FusedFrame(
                f, np.array(rows, dtype=np.int64)[order], tuple(f"ID{rows[i]}" for i in order),
                np.array(pos)[order], np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
                np.ones(n, dtype=np.int8), np.ones(n, dtype=np.int16),
            )
        )  # fmt: skip
    return out


def label_all(ms: MarkerSet, frames: list[FusedFrame]) -> list[FusedFrame]:
    labeller = Labeller(ms)
    return [labeller.step(f) for f in frames]


def test_the_same_subject_is_labelled_after_the_frames_learned(cmu_set: MarkerSet) -> None:
    scene = get_scene(f"c3d:{CMU}")
    out = label_all(cmu_set, fused_frames(scene.positions_mm, first=LEARN_FRAMES))
    score = score_labels(out, scene.positions_mm, scene.labels)
    assert score.correct > 0.985, score.table()
    assert score.wrong == 0.0 and score.wrong_runs_over_5 == 0, score.table()
    held: dict[int, set[str]] = {}
    for f in out:
        for i, lab in zip(f.ids.tolist(), f.labels, strict=True):
            if lab in cmu_set.markers:
                held.setdefault(i, set()).add(lab)
    assert all(len(v) == 1 for v in held.values())  # a label sticks to its ID while it lives
    assert sum(lab in cmu_set.markers for lab in out[-1].labels) >= 39  # new IDs relabelled from neighbours


@pytest.mark.parametrize(("scale", "start"), [(1.15, 300), (0.85, 400)])
def test_a_new_subject_of_other_proportions_is_labelled(cmu_set: MarkerSet, scale: float, start: int) -> None:
    scene = get_scene(f"subject:{CMU}?scale={scale}&start={start}")
    frames = fused_frames(scene.positions_mm)
    out = label_all(cmu_set, frames)
    score = score_labels(out, scene.positions_mm, scene.labels)
    assert score.correct > 0.95 and score.wrong <= 0.001, score.table()
    in_first_second = score_labels(out[:120], scene.positions_mm, scene.labels)
    assert in_first_second.correct > 0.8 and in_first_second.wrong == 0.0, in_first_second.table()


def test_two_identical_subjects_stay_unlabelled_rather_than_guessed(cmu_set: MarkerSet) -> None:
    scene = get_scene(f"c3d:{CMU}")
    one = scene.positions_mm[LEARN_FRAMES : LEARN_FRAMES + 90]
    twins = np.concatenate([one, one + np.array([3000.0, 0.0, 0.0])], axis=1)
    out = label_all(cmu_set, fused_frames(twins))
    assert not any(lab in cmu_set.markers for f in out for lab in f.labels)


def test_score_labels_counts_correct_wrong_unlabelled_and_ghosts() -> None:
    truth = np.array([[[0.0, 0, 0], [100.0, 0, 0], [200.0, 0, 0]]])
    frame = FusedFrame(
        0, np.array([1, 2, 3, 4]), ("A", "C", "ID3", "B"),
        np.array([[1.0, 0, 0], [101.0, 0, 0], [199.0, 0, 0], [900.0, 0, 0]]),
        np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 3)), np.ones(4, dtype=np.int8), np.ones(4, dtype=np.int16),
    )  # fmt: skip
    score = score_labels([frame], truth, ("A", "B", "C"))
    assert (
        score.samples == 3 and score.correct == pytest.approx(1 / 3) and score.wrong == pytest.approx(1 / 3)
    )
    assert score.unlabelled == pytest.approx(1 / 3) and score.ghost_labelled == 1


def test_the_config_markerset_labels_the_live_tracker(cmu_set: MarkerSet, tmp_path: Path) -> None:
    from appliance.compose import default_tracker
    from appliance.config import default_config_text, parse_config
    from appliance.tracking_setup import build_setup

    path = tmp_path / "set.json"
    save_markerset(cmu_set, path)
    data = tomllib.loads(default_config_text())
    data.setdefault("fusion", {})["markerset"] = str(path)
    config = parse_config(data, "test")
    tracker = default_tracker(config, build_setup(config))
    assert isinstance(tracker, LabelledTracker)
    assert tracker.labeller.markerset.markers == cmu_set.markers


@pytest.mark.slow
def test_simulate_with_a_markerset_records_named_markers(cmu_set: MarkerSet, tmp_path: Path) -> None:
    path, out, js = tmp_path / "set.json", tmp_path / "take.mcap", tmp_path / "score.json"
    save_markerset(cmu_set, path)
    argv = ["simulate", "--scene", f"c3d:{CMU}", "--rig", "ring", "--frames", "40", "--start", "240"]
    assert main([*argv, "--markerset", str(path), "--out", str(out)]) == 0
    truth = f"scene:c3d:{CMU}"
    assert main(["evaluate", str(out), "--truth", truth, "--labels", "--json", str(js)]) == 0
    labels = json.loads(js.read_text())["labels"]
    assert labels["correct"] > 0.7 and labels["wrong"] < 0.01


def test_two_ids_the_tracker_swaps_do_not_keep_each_others_labels(cmu_set: MarkerSet) -> None:
    """A tracker swapping two neighbours' IDs (a finger and a wrist marker, as nview did on 85_02 after the
    finger's occlusion): the labels change places with them within 3 frames, never held wrong for more."""
    scene = get_scene(f"c3d:{CMU}")
    frames = fused_frames(scene.positions_mm, first=LEARN_FRAMES)
    a, b = scene.labels.index("Male:RFIN"), scene.labels.index("Male:RWRB")
    swapped = []
    for f in frames:
        if 100 <= f.frame_index - LEARN_FRAMES < 160:  # for 60 frames, the two IDs sit on each other's marker
            truth = scene.positions_mm[f.frame_index]
            ra = int(np.argmin(np.linalg.norm(f.p_mm - truth[a], axis=1)))
            rb = int(np.argmin(np.linalg.norm(f.p_mm - truth[b], axis=1)))
            ids = f.ids.copy()
            ids[ra], ids[rb] = f.ids[rb], f.ids[ra]
            f = replace(f, ids=ids)
        swapped.append(f)
    score = score_labels(label_all(cmu_set, swapped), scene.positions_mm, scene.labels)
    assert score.wrong_runs_over_5 == 0 and score.longest_wrong_run <= 3, score.table()


def test_the_two_marker_segments_are_labelled_within_half_a_second(cmu_set: MarkerSet) -> None:
    """Toe and foot, knee and shin (segments of 2 markers, which no triangle seeds) are labelled from their
    labelled neighbours as pairs of tracks, within 60 frames of the subject coming into view."""
    scene = get_scene(f"c3d:{CMU}")
    out = label_all(cmu_set, fused_frames(scene.positions_mm[: LEARN_FRAMES + 60], first=LEARN_FRAMES))
    have = set(out[-1].labels)
    assert {"Male:LTOE", "Male:LMT5", "Male:RKNE", "Male:RSHN"} <= have, sorted(have)


def test_score_labels_can_stop_scoring_a_truth_label_where_it_jumps_to_another_marker() -> None:
    """A vendor's label that jumps to another marker (gait9) no longer names the marker the labeller follows."""
    truth = np.array([[[0.0, 0, 0], [100.0, 0, 0]]] * 4)
    truth[2:, 0] = [100.0, 0, 0]  # from frame 2 the vendor's A sits on B's marker ...
    truth[2:, 1] = [0.0, 0, 0]  # ... and B on A's: the two labels exchanged
    frames = [
        FusedFrame(
            f,
            np.array([1, 2]),
            ("A", "B"),
            np.array([[1.0, 0, 0], [101.0, 0, 0]]),
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            np.ones(2, dtype=np.int8),
            np.ones(2, dtype=np.int16),
        )
        for f in range(4)
    ]
    raw = score_labels(frames, truth, ("A", "B"))
    assert raw.samples == 8 and raw.correct == pytest.approx(0.5) and raw.wrong == pytest.approx(0.5)
    cut = score_labels(frames, truth, ("A", "B"), cut_jumps_mm=30.0)
    assert cut.samples == 4 and cut.correct == 1.0 and cut.ghost_labelled == 4  # frames 2-3 are not scored
    late = score_labels(frames, truth, ("A", "B"), first_frame=2, cut_jumps_mm=30.0)
    assert late.samples == 4 and late.wrong == 1.0  # no jump after frame 2: the labels are scored as they are


def test_a_smaller_subject_is_labelled_within_a_few_frames_of_coming_into_view(cmu_set: MarkerSet) -> None:
    """The ×0.85 subject's segments fit near the lower scale bound: a base triangle is matched on its mean side
    ratio, and a segment labelled at once narrows the scale for the others in the same frame (it took 21 frames
    when each side had to pass the bound alone and one search ran per frame)."""
    scene = get_scene(f"subject:{CMU}?scale=0.85&start=400")
    out = label_all(cmu_set, fused_frames(scene.positions_mm[:60]))
    first = next(k for k, f in enumerate(out) if sum(lab in cmu_set.markers for lab in f.labels) >= 40)
    assert first <= 8, first
    assert score_labels(out, scene.positions_mm, scene.labels).wrong == 0.0


@pytest.mark.parametrize(
    ("scene_spec", "first", "hidden"),
    [(f"c3d:{CMU}", LEARN_FRAMES, "RBHD"), (f"subject:{CMU}?scale=1.15&start=300", 0, "LFHD")],
)
def test_a_four_marker_segment_seen_three_of_four_is_labelled_never_turned(
    cmu_set: MarkerSet, scene_spec: str, first: int, hidden: str
) -> None:
    """A head whose 4th marker is never seen is labelled from its 3 (every triangle of the segment tried, so
    the head turned by one marker meets the right placement as a rival, and loses); no label is wrong."""
    scene = get_scene(scene_spec)
    positions = np.array(scene.positions_mm[: first + 200])
    positions[:, scene.labels.index(f"Male:{hidden}")] = np.nan
    out = label_all(cmu_set, fused_frames(positions, first=first))
    score = score_labels(out, positions, scene.labels)
    assert score.wrong == 0.0, score.table()
    head = {f"Male:{n}" for n in ("LFHD", "RFHD", "LBHD", "RBHD")} - {f"Male:{hidden}"}
    late = out[30:]
    seen = sum(lab in head for f in late for lab in f.labels)
    assert seen >= 0.9 * 3 * len(late)  # the 3 head markers seen carry their labels from frame 30 on


@pytest.mark.parametrize("hidden", ["RWRB", "T10"])
def test_a_segment_whose_widest_triangle_has_a_hidden_marker_is_labelled_at_once(
    cmu_set: MarkerSet, hidden: str
) -> None:
    """The tracker gives a subject coming into view without some markers: a 5- or 6-marker segment (the right arm,
    the torso) missing a marker of its widest triangle is found from its other triangles, so the ×0.85 subject
    carries 40 of its 41 labels within 5 frames, none wrong (it stayed unlabelled for the whole 60 frames
    when only the widest triangle was searched)."""
    scene = get_scene(f"subject:{CMU}?scale=0.85&start=400")
    positions = np.array(scene.positions_mm[:60])
    positions[:, scene.labels.index(f"Male:{hidden}")] = np.nan
    out = label_all(cmu_set, fused_frames(positions, seed=1))
    first = next(
        (k for k, f in enumerate(out) if sum(lab in cmu_set.markers for lab in f.labels) >= 40), None
    )
    assert first is not None and first <= 5, first
    assert score_labels(out, positions, scene.labels).wrong == 0.0


def test_a_larger_subjects_shoulder_keeps_its_label_as_its_arm_moves(cmu_set: MarkerSet) -> None:
    """The ×1.15 subject's shoulder marker moves 15 % further on its upper arm than the subject learned: its
    segment's tolerances grow with the segment's scale, so LSHO keeps its label (it lost it for 25 of
    frames 152-301 through the mock when they did not)."""
    scene = get_scene(f"subject:{CMU}?scale=1.15&start=300")
    out = label_all(cmu_set, fused_frames(scene.positions_mm))
    k = scene.labels.index("Male:LSHO")
    held = seen = 0
    for f in out[30:]:
        truth = scene.positions_mm[f.frame_index, k]
        if np.all(np.isfinite(truth)):
            d = np.linalg.norm(f.p_mm - truth, axis=1)
            r = int(np.argmin(d))
            seen += int(d[r] < 30.0)
            held += int(d[r] < 30.0 and f.labels[r] == "Male:LSHO")
    assert seen > 400 and held >= 0.99 * seen, (held, seen)
    assert score_labels(out, scene.positions_mm, scene.labels).wrong == 0.0


# The markers the mock's `ring` rig gives of 85_02 in its first frame in view (frame 241): 25 of 41, no segment
# whole enough to decide alone (the torso 4 of 6, the pelvis and the head 2 of 4, the right arm 3 of 5).
FIRST_SEEN = [
    "C7",
    "LANK",
    "LBHD",
    "LELB",
    "LFHD",
    "LFIN",
    "LFRM",
    "LFWT",
    "LKNE",
    "LSHN",
    "LSHO",
    "LTHI",
    "LTOE",
    "LUPA",
    "RANK",
    "RELB",
    "RFRM",
    "RFWT",
    "RHEE",
    "RSHN",
    "RSHO",
    "RUPA",
    "RWRB",
    "STRN",
    "T10",
]


def test_the_first_frame_in_view_is_labelled_from_two_segments_together(cmu_set: MarkerSet) -> None:
    """The subject's first frame seen as the mock gives it: the torso 4 of 6 and the left arm's 3-marker
    segment, neither enough alone, are placed together, confirmed by the stable pairs between them (it was
    left wholly unlabelled); nothing is labelled wrong."""
    scene = get_scene(f"c3d:{CMU}")
    positions = np.array(scene.positions_mm[: LEARN_FRAMES + 20])
    hidden = [k for k, name in enumerate(scene.labels) if name.removeprefix("Male:") not in FIRST_SEEN]
    positions[LEARN_FRAMES, hidden] = np.nan
    out = label_all(cmu_set, fused_frames(positions, first=LEARN_FRAMES))
    first = {lab.removeprefix("Male:") for lab in out[0].labels if lab in cmu_set.markers}
    assert {"STRN", "C7", "T10", "RSHO", "LSHO", "LUPA", "LELB"} <= first, sorted(first)
    assert score_labels(out, positions, scene.labels).wrong == 0.0


def test_two_markers_of_a_foot_seen_are_labelled_from_its_neighbours(cmu_set: MarkerSet) -> None:
    """The right foot's heel and ankle seen without its toe markers (2 of its 4, no triangle to place it):
    labelled as a pair of tracks by the shank and knee, from the first frame (they stayed unlabelled while the
    toes were hidden)."""
    scene = get_scene(f"c3d:{CMU}")
    positions = np.array(scene.positions_mm[: LEARN_FRAMES + 30])
    for name in ("Male:RMT5", "Male:RTOE"):
        positions[LEARN_FRAMES : LEARN_FRAMES + 20, scene.labels.index(name)] = np.nan
    out = label_all(cmu_set, fused_frames(positions, first=LEARN_FRAMES))
    assert all({"Male:RANK", "Male:RHEE"} <= set(f.labels) for f in out[1:20])
    assert score_labels(out, positions, scene.labels).wrong == 0.0


def test_a_subject_seen_whole_carries_every_label_from_its_second_frame(cmu_set: MarkerSet) -> None:
    """A bent hand fits its learned shape loosely, so its markers are each plausible for a neighbour's track:
    the one pairing that fits (`LWRA` / `LFIN`, a wrist's two markers) and a label whose rivals fit far worse
    are taken, and all 41 markers carry their labels from the second frame (39 before, 41 from frame 12)."""
    scene = get_scene(f"c3d:{CMU}")
    out = label_all(cmu_set, fused_frames(scene.positions_mm[: LEARN_FRAMES + 5], first=LEARN_FRAMES))
    assert all(sum(lab in cmu_set.markers for lab in f.labels) == 41 for f in out[1:5])
    assert score_labels(out, scene.positions_mm, scene.labels).wrong == 0.0


def test_a_toe_pair_alike_to_its_foot_is_told_apart_by_its_shape(cmu_set: MarkerSet) -> None:
    """The left toe and 5th metatarsal (58 mm apart) come into view with the knee hidden: their distances to
    the ankle and heel differ by 4-5 mm, so the pair fits crossed nearly as well; a proper fit with the ankle and
    heel tells them apart (a mirror image does not fit), so both are labelled within 3 frames of appearing (it
    took 11), never swapped."""
    scene = get_scene(f"c3d:{CMU}")
    start = 300
    positions = np.array(scene.positions_mm[: start + 30])
    positions[start:, scene.labels.index("Male:LKNE")] = np.nan
    for name in ("Male:LTOE", "Male:LMT5"):
        positions[start : start + 10, scene.labels.index(name)] = np.nan
    out = label_all(cmu_set, fused_frames(positions, first=start))
    assert all({"Male:LTOE", "Male:LMT5"} <= set(f.labels) for f in out[12:])
    assert score_labels(out, positions, scene.labels).wrong == 0.0


def test_a_foot_seen_two_of_four_is_labelled_when_its_two_tracks_are_the_only_free_ones(
    cmu_set: MarkerSet,
) -> None:
    """Every other marker labelled, no ghost, the right heel and ankle come into view with the toes hidden:
    two free tracks, no triangle, but the pair of them is placed by its neighbours at once (the search stopped
    under 3 free tracks, and they stayed unlabelled)."""
    scene = get_scene(f"c3d:{CMU}")
    positions = np.array(scene.positions_mm[: LEARN_FRAMES + 30])
    for name in ("Male:RMT5", "Male:RTOE"):
        positions[LEARN_FRAMES:, scene.labels.index(name)] = np.nan
    for name in ("Male:RANK", "Male:RHEE"):
        positions[LEARN_FRAMES : LEARN_FRAMES + 5, scene.labels.index(name)] = np.nan
    frames = []
    for f in fused_frames(positions, first=LEARN_FRAMES):
        keep = f.ids != 10**6  # no ghost
        n = int(keep.sum())
        frames.append(
            replace(
                f, ids=f.ids[keep], labels=tuple(np.array(f.labels)[keep]), p_mm=f.p_mm[keep],
                v_mm_s=np.zeros((n, 3)), a_mm_s2=np.zeros((n, 3)), err_p_mm=np.zeros((n, 3)),
                marker_class=f.marker_class[keep], n_sources=f.n_sources[keep],
            )
        )  # fmt: skip
    out = label_all(cmu_set, frames)
    assert all({"Male:RANK", "Male:RHEE"} <= set(f.labels) for f in out[6:])
    assert score_labels(out, positions, scene.labels).wrong == 0.0


def test_a_head_seeded_turned_over_is_turned_back_once_its_torso_is_labelled(
    cmu_set: MarkerSet, tmp_path: Path
) -> None:
    """85_02 from frame 500, upside down in a flip, through the mock on `ring`: the head's four markers are flat,
    so it is first seeded as its mirror image turned over (left and right exchanged, upright). Nothing tells the
    two apart until the torso is labelled, so the head's labels are held but not given out (`turn_confirm`);
    then the stable pairs between them say it is turned over, and its labels are turned back and given. Given at
    once, the mirrored head was wrong for 28 frames (6 % of the take's samples); without the turn it stayed
    wrong for the rest of the take (9.7 %)."""
    path, out = tmp_path / "set.json", tmp_path / "take.mcap"
    save_markerset(cmu_set, path)
    argv = ["simulate", "--scene", f"c3d:{CMU}", "--rig", "ring", "--frames", "45", "--start", "500"]
    assert main([*argv, "--markerset", str(path), "--out", str(out)]) == 0
    scene = get_scene(f"c3d:{CMU}")
    fused = list(RecordingReader(out).fused())
    head = {"Male:LFHD", "Male:RFHD", "Male:LBHD", "Male:RBHD"}
    score = score_labels(fused, scene.positions_mm, scene.labels)
    assert score.wrong == 0.0 and score.ghost_labelled == 0, score.table()
    late = score_labels(fused, scene.positions_mm, scene.labels, first_frame=535)
    assert late.wrong == 0.0 and late.correct > 0.9, late.table()
    assert all(head <= set(f.labels) for f in fused[35:])
    # the same take labelled again, the head given at once: mirrored first, then turned back
    labeller = Labeller(cmu_set, LabellingConfig(turn_confirm=0.0))
    given = [labeller.step(f) for f in fused]
    assert any(head <= set(f.labels) for f in given[:10])
    assert score_labels(given, scene.positions_mm, scene.labels).wrong > 0.03
    assert score_labels(given, scene.positions_mm, scene.labels, first_frame=535).wrong == 0.0
    # ... and without the turn it keeps the mirrored head
    labeller = Labeller(cmu_set, LabellingConfig(turn_confirm=0.0, turn_segments=False))
    kept = score_labels([labeller.step(f) for f in fused], scene.positions_mm, scene.labels, first_frame=535)
    assert kept.wrong > 0.05, kept.table()


def test_a_pelvis_seeded_alone_on_the_head_of_a_subject_upside_down_gives_way_to_the_body(
    cmu_set: MarkerSet, tmp_path: Path
) -> None:
    """A new subject (85_02's segments ×1.15) first seen upside down (from frame 550): the pelvis, the only
    segment that decides alone, is seeded on four head and shoulder tracks, and then refutes every right
    placement beside it (it was held for the whole take: 2.8 % correct, 11.9 % wrong, 85 % unlabelled).
    Still alone 3 frames later, it is challenged by the body-wide search over every track (its own too): the
    torso and right arm placed together break its stable pairs to them, so they replace it, and the rest of
    the body is labelled from them (260 frames: 93.97 % correct, 0.23 % wrong; from frame 120 100 %)."""
    path, out = tmp_path / "set.json", tmp_path / "take.mcap"
    save_markerset(cmu_set, path)
    spec = f"subject:{CMU}?scale=1.15&start=550"
    argv = ["simulate", "--scene", spec, "--rig", "ring", "--frames", "120", "--seed", "2"]
    assert main([*argv, "--markerset", str(path), "--out", str(out)]) == 0
    scene = get_scene(spec, 2)
    fused = list(RecordingReader(out).fused())
    score = score_labels(fused, scene.positions_mm, scene.labels)
    assert score.wrong < 0.02, score.table()
    late = score_labels(fused, scene.positions_mm, scene.labels, first_frame=60)
    assert late.wrong == 0.0 and late.correct > 0.99, late.table()
    # the same take labelled again without the challenge (nor the rivals that would also mend it) keeps wrong labels
    labeller = Labeller(cmu_set, LabellingConfig(challenge_lone=False, rival_restart=False, turn_confirm=0.0))
    kept = score_labels([labeller.step(f) for f in fused], scene.positions_mm, scene.labels, first_frame=60)
    assert kept.wrong > 0.05, kept.table()


# the rules that came after a start's own: each older rule is shown on its own, without them
# the later rules off: what an earlier rule does alone (each later one has its own test)
_ALONE = {"rival_restart": False, "turn_confirm": 0.0, "complete": False, "tie_pairs": 0, "dominant_pairs": 0}


def _far_start(
    cmu_set: MarkerSet,
    tmp_path: Path,
    scale: float,
    start: int,
    option: str,
    values: tuple[object, object],
    base: dict[str, object] | None = None,
) -> dict[object, LabelScore]:
    """A new subject (85_02's segments × `scale`) from frame `start`, 120 frames through the mock on `ring`
    (`--seed 5`, as `bench/far_starts.py`), labelled with the `LabellingConfig` field `option` at each value
    (the other fields `base`, else the defaults)."""
    spec = f"subject:{CMU}?scale={scale}&start={start}"
    out = tmp_path / "take.mcap"
    argv = ["simulate", "--scene", spec, "--rig", "ring", "--frames", "120", "--seed", "5"]
    assert main([*argv, "--out", str(out)]) == 0
    scene = get_scene(spec, 5)
    fused = list(RecordingReader(out).fused())
    scores = {}
    for value in values:
        labeller = Labeller(cmu_set, LabellingConfig(**{**(base or {}), option: value}))  # type: ignore[arg-type]
        scores[value] = score_labels([labeller.step(f) for f in fused], scene.positions_mm, scene.labels)
    return scores


def test_a_subject_that_comes_in_upside_down_is_labelled_from_the_start_that_grows_a_body(
    cmu_set: MarkerSet, tmp_path: Path
) -> None:
    """A new subject (×0.9) first seen in 85_02's twist (from frame 550): the usual search starts from the
    segment that wins alone, which there is wrong, and grows a few wrong segments around it that agree with each
    other (it held 29 % of the take's samples wrong, none correct). With nothing labelled and the usual
    search's labels no body, each other way to start is grown in a sandbox and the one that holds together best
    is kept (`body_start`)."""
    scores = _far_start(cmu_set, tmp_path, 0.9, 550, "body_start", (True, False), _ALONE)
    assert scores[True].wrong < 0.01 and scores[True].correct > 0.85, scores[True].table()
    assert scores[False].wrong > 0.2, scores[False].table()


def test_a_first_labelling_that_breaks_its_own_stable_pairs_is_not_kept(
    cmu_set: MarkerSet, tmp_path: Path
) -> None:
    """A new subject (×0.85) first seen mid-jump (85_02 from frame 450): in its first frame every way to start
    labels a few segments whose stable pairs to each other break (the head on three pelvis tracks: 10 labels,
    11 pairs broken), and those labels were held for the whole take (35.5 % wrong, none correct). Labels that
    break `body_reject_broken` stable pairs between them are no body: nothing is labelled, and the next frames
    are searched again."""
    scores = _far_start(cmu_set, tmp_path, 0.85, 450, "body_reject_broken", (3, 0), _ALONE)
    assert scores[3].wrong < 0.01 and scores[3].correct > 0.9, scores[3].table()
    assert scores[0].wrong > 0.2, scores[0].table()


def test_a_first_labelling_that_blocks_the_body_gives_way_to_a_rival_started_later(
    cmu_set: MarkerSet, tmp_path: Path
) -> None:
    """85_02 itself (×1.0) first seen mid-jump (from frame 500): the first labelling places the left shank on
    the right arm (its triangle fits there at 7.1 mm RMS, on its own markers at 9.1) and holds the head
    mirrored, and so blocks the arm and the torso: it stayed short of the tracks seen for the whole take (late
    in it 39 % correct, 20 % wrong). A fresh labeller started beside it while it is short labels the body
    whole in another pose, and its labels replace the first ones (`_rivals`)."""
    scores = _far_start(cmu_set, tmp_path, 1.0, 500, "rival_restart", (True, False))
    assert scores[True].wrong < 0.05, scores[True].table()
    # without: the wrong segments are mostly held, not given (`_hidden`), but the body stays unlabelled
    assert scores[False].correct < 0.5 and scores[False].wrong > 0.02, scores[False].table()
    spec = f"subject:{CMU}?scale=1.0&start=500"
    scene = get_scene(spec, 5)
    labeller = Labeller(cmu_set)
    out = [labeller.step(f) for f in RecordingReader(tmp_path / "take.mcap").fused()]
    assert labeller.rivals_taken >= 1
    late = score_labels(out, scene.positions_mm, scene.labels, first_frame=60)
    assert late.wrong == 0.0 and late.correct > 0.95, late.table()


@pytest.mark.parametrize("swap_loose", [0.7, 0.0])
def test_a_toe_and_fifth_metatarsal_labelled_the_wrong_way_round_are_put_right(
    cmu_set: MarkerSet, swap_loose: float
) -> None:
    """A ×0.9 subject (85_02 from frame 350): the right foot's toe and 5th metatarsal labelled on each other's
    track, as a seed did on this take through the mock. Their distances to the ankle and heel differ by only
    16–24 mm, inside every pair's gate, so no pair breaks; the foot's fit as labelled is poor and exchanged it
    is good, so the labels change places within 20 frames (`swap_loose`). Without it they stay wrong."""
    scene = get_scene(f"subject:{CMU}?scale=0.9&start=350")
    frames = fused_frames(scene.positions_mm, seed=3)[:120]
    labeller = Labeller(cmu_set, LabellingConfig(swap_loose=swap_loose))
    toe, mt5 = cmu_set.markers.index("Male:RTOE"), cmu_set.markers.index("Male:RMT5")
    out = [labeller.step(f) for f in frames[:40]]
    assert labeller.holder.get(toe) is not None and labeller.holder.get(mt5) is not None
    a, b = labeller.holder[toe], labeller.holder[mt5]
    labeller._assign(a, mt5)  # the two labels on each other's track
    labeller._assign(b, toe)
    out += [labeller.step(f) for f in frames[40:]]
    late = score_labels(out[60:], scene.positions_mm, scene.labels)
    if swap_loose:
        assert late.wrong == 0.0 and late.correct > 0.99, late.table()
    else:
        assert late.wrong > 0.04, late.table()


def test_the_last_free_labels_of_a_body_are_assigned_together_by_their_pairs(
    cmu_set: MarkerSet, tmp_path: Path
) -> None:
    """A new subject (×1.1) first seen in 85_02's twist (from frame 500): its torso (CLAV, STRN, C7, T10, RBAC,
    RSHO) twists 14-26 mm RMS away from the shape learned standing, so no placement of it fits, and each of
    its free labels is plausible on two or three of the five free tracks, so none is grown (the torso stayed
    unlabelled for 150 frames). Costed together by their stable pairs to the labelled body, one assignment wins
    by far (39 against 73 for the next), and each of its pairs holds when forbidden (`_complete`)."""
    scores = _far_start(cmu_set, tmp_path, 1.1, 500, "complete", (True, False))
    assert scores[True].wrong == 0.0 and scores[True].correct > 0.88, scores[True].table()
    assert scores[False].correct < 0.8, scores[False].table()


def test_a_segment_placed_on_another_limb_is_held_until_tied_to_the_body(
    cmu_set: MarkerSet, tmp_path: Path
) -> None:
    """85_02 (×1.0) first seen upside down (from frame 550): three of the head's markers are placed on a
    shoulder, the sternum and the back of the head, beside a mirrored pelvis that is held (`turn_confirm`),
    and were given out for 33 frames (2.3 % wrong). A group of markers is given out only once tied to the body:
    4 or more placed together, or stable pairs to tied groups kept close (`_hidden`)."""
    scores = _far_start(cmu_set, tmp_path, 1.0, 550, "tie_pairs", (3, 0))
    assert scores[3].wrong == 0.0 and scores[3].wrong_runs_over_5 == 0, scores[3].table()
    assert scores[0].wrong > 0.01, scores[0].table()


def test_a_label_is_not_grown_on_three_pairs_alone(cmu_set: MarkerSet, tmp_path: Path) -> None:
    """A new subject (×1.1) first seen mid-jump (from frame 450), its left arm labelled: the shoulder
    marker's own track is 54 mm nearer the upper arm than learned (the arm raised), and the back of the head,
    beside it, fits its three pairs (two on the arm, one to the forearm) within a third of a tolerance; it was
    grown there as dominant for 12 frames. A dominant label needs `dominant_pairs` (4) pairs."""
    scores = _far_start(cmu_set, tmp_path, 1.1, 450, "dominant_pairs", (4, 0))
    assert scores[4].wrong == 0.0, scores[4].table()
    assert scores[0].wrong > 0.001, scores[0].table()


def test_a_placed_segment_leaves_a_marker_free_when_two_tracks_lie_near_its_prediction(
    cmu_set: MarkerSet, tmp_path: Path
) -> None:
    """A new subject (×0.95) first seen crouched in 85_02's jump (from frame 425): the torso, twisted from the
    shape learned standing, predicts C7 between C7's track and the back of the head's, and C7 took the head's
    for 87 frames (0.9 % wrong). A predicted marker with a second track nearly as near takes neither
    (`predict_ambiguous`); its label is grown from its pairs once they tell the two apart."""
    scores = _far_start(cmu_set, tmp_path, 0.95, 425, "predict_ambiguous", (0.5, 0.0))
    assert scores[0.5].wrong == 0.0, scores[0.5].table()
    assert scores[0.0].wrong > 0.005, scores[0.0].table()
