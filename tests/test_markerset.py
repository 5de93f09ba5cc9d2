"""Marker-set files and learning them from a labelled take (issue 14), and the rescaled test subjects."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cli.main import main
from fusion.markerset import MarkerSet, learn_markerset, load_markerset, save_markerset
from mvcap.errors import ConfigError, DataFileError
from mvcap.world import get_scene

DATA = Path(__file__).parent / "data"
CMU = DATA / "c3d" / "85_02.c3d"


def _short(name: str) -> str:
    return name.rsplit(":", maxsplit=1)[-1]


@pytest.fixture(scope="module")
def cmu_set() -> MarkerSet:
    scene = get_scene(f"c3d:{CMU}")
    return learn_markerset(scene.positions_mm[:240], scene.labels, name="cmu41")


def test_learning_finds_the_rigid_segments_of_the_cmu_set(cmu_set: MarkerSet) -> None:
    segments = [{_short(n) for n in s.markers} for s in cmu_set.segments]
    assert {"LFHD", "RFHD", "LBHD", "RBHD"} in segments  # the head band
    assert {"LFWT", "RFWT", "LBWT", "RBWT"} in segments  # the pelvis
    assert len(cmu_set.markers) == 41
    for seg in cmu_set.segments:
        assert np.nanmax(seg.spread_mm) < 6.0  # every pair inside a segment stays within the threshold
        shape = np.linalg.norm(seg.template_mm[:, None] - seg.template_mm[None], axis=2)
        np.testing.assert_allclose(shape, seg.distance_mm, atol=2.0)  # the mean shape has the mean distances


def test_a_marker_set_file_round_trips(cmu_set: MarkerSet, tmp_path: Path) -> None:
    path = tmp_path / "set.json"
    save_markerset(cmu_set, path)
    data = json.loads(path.read_text())
    assert data["format"] == "mvcap-markerset" and data["schema_version"] == 1
    back = load_markerset(path)
    assert back.markers == cmu_set.markers
    assert [s.markers for s in back.segments] == [s.markers for s in cmu_set.segments]
    np.testing.assert_allclose(back.distance_mm, cmu_set.distance_mm, atol=1e-3, equal_nan=True)
    np.testing.assert_allclose(back.segments[0].template_mm, cmu_set.segments[0].template_mm, atol=1e-3)
    assert len(back.neighbourhoods) == len(cmu_set.neighbourhoods)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda d: d.update(format="mvcap-rig"), "format"),
        (lambda d: d.update(schema_version=7), "schema_version"),
        (lambda d: d["segments"][0].update(markers=["NOPE", "NADA"]), "NOPE"),
        (lambda d: d["segments"][0].update(template_mm=[[1, 2]]), "template_mm"),
        (lambda d: d["pairs"].pop("spread_mm"), "spread_mm"),
    ],
)
def test_a_bad_marker_set_file_names_the_file_and_the_field(
    cmu_set: MarkerSet, tmp_path: Path, change: Callable[[dict[str, Any]], object], words: str
) -> None:
    path = tmp_path / "bad.json"
    save_markerset(cmu_set, path)
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    with pytest.raises(DataFileError) as err:
        load_markerset(path)
    assert "bad.json" in str(err.value) and words in str(err.value)


def test_markerset_learn_command_writes_a_set(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cmu.json"
    assert main(["markerset", "learn", "--take", str(CMU), "--frames", "0:240", "--out", str(out)]) == 0
    assert "41 markers" in capsys.readouterr().out
    ms = load_markerset(out)
    assert ms.meta["frames"] == [0, 240] and ms.name == "cmu"
    assert main(["markerset", "learn", "--take", str(CMU), "--frames", "5:5", "--out", str(out)]) == 2


def test_a_rescaled_subject_scales_every_segment_and_starts_later() -> None:
    source = get_scene(f"c3d:{CMU}")
    big = get_scene(f"subject:{CMU}?scale=1.15&start=300")
    assert big.n_frames == source.n_frames - 300 and big.labels == source.labels
    assert big.name.startswith("c3d:")  # presets are placed around its motion
    a, b = source.labels.index("Male:LFHD"), source.labels.index("Male:RBHD")
    d_src = np.linalg.norm(source.positions_mm[300:, a] - source.positions_mm[300:, b], axis=1)
    d_big = np.linalg.norm(big.positions_mm[:, a] - big.positions_mm[:, b], axis=1)
    np.testing.assert_allclose(d_big, 1.15 * d_src, rtol=1e-9)
    floor = np.nanpercentile(source.positions_mm[..., 2], 1.0)
    assert abs(np.nanpercentile(big.positions_mm[..., 2], 1.0) - floor) < 30.0  # still on the floor


@pytest.mark.parametrize("query", ["scale=3", "start=-1", "size=2", "scale=big", "start=5000"])
def test_a_bad_subject_option_is_refused(query: str) -> None:
    with pytest.raises(ConfigError):
        get_scene(f"subject:{CMU}?{query}")


GAIT9_FIRST_HALF = DATA / "bts_gait9" / "tracks_3d_first_half.npz"


def test_a_label_put_on_another_marker_for_some_frames_does_not_break_its_segment(cmu_set: MarkerSet) -> None:
    scene = get_scene(f"c3d:{CMU}")
    take = scene.positions_mm[:240].copy()
    a, b = scene.labels.index("Male:LFHD"), scene.labels.index("Male:LTOE")
    take[50:62, a] = take[50:62, b]  # the LFHD label on the toe for 12 frames, as a vendor's label jumps ...
    take[149, a] = np.nan
    take[150:156, a] = take[150:156, b]  # ... and after a gap
    d = np.linalg.norm(take[:, a] - take[:, scene.labels.index("Male:RFHD")], axis=1)
    assert np.nanstd(d) > 100.0  # plain statistics would see no rigid head at all
    learned = learn_markerset(take, scene.labels)
    assert [s.markers for s in learned.segments] == [s.markers for s in cmu_set.segments]
    head = next(s for s in learned.segments if "Male:LFHD" in s.markers)
    clean = next(s for s in cmu_set.segments if "Male:LFHD" in s.markers)
    assert np.nanmax(head.spread_mm) < 6.0
    np.testing.assert_allclose(head.distance_mm, clean.distance_mm, atol=0.5)
    np.testing.assert_allclose(
        head.template_mm, clean.template_mm, atol=0.5
    )  # the mislabelled frames left out


def test_a_clean_take_keeps_every_pair_as_it_varies(cmu_set: MarkerSet) -> None:
    """Mislabelled samples are left out; a pair that genuinely moves, however briefly, keeps its spread."""
    take = get_scene(f"c3d:{CMU}").positions_mm[:240]
    d = np.linalg.norm(take[:, :, None, :] - take[:, None, :, :], axis=3)  # (F, M, M)
    plain_sd, plain_mean = np.nanstd(d, axis=0, ddof=1), np.nanmean(d, axis=0)
    used = plain_sd < 15.0  # every pair a segment, a neighbourhood or the labeller's rigid pairs can use
    np.testing.assert_allclose(cmu_set.spread_mm[used], plain_sd[used], atol=0.05)
    np.testing.assert_allclose(cmu_set.distance_mm[used], plain_mean[used], atol=0.05)
    np.testing.assert_allclose(cmu_set.spread_mm, plain_sd, atol=0.5)  # loose pairs: trimmed, barely


def test_learning_gait9_from_the_vendors_jumping_labels_finds_its_knees_and_feet() -> None:
    """The vendor's labels on the real BTS gait take move between markers (issue 12): the set learned from its
    first half still holds each knee's and foot's markers together, within the segment threshold."""
    from appliance.offline import labelled_take

    take, labels, _rate, _up = labelled_take(GAIT9_FIRST_HALF)
    learned = learn_markerset(take, labels, name="gait9")
    segments = [set(s.markers) for s in learned.segments]
    assert {
        "l knee 1",
        "l knee 2",
    } in segments  # their distance SD is 23 mm over the vendor's labels, 2 without
    assert {"r knee 1", "r knee 2", "r bar 2", "r mall", "Mk20"} in segments
    assert {"l mall", "l met", "Mk23", "Mk29"} in segments
    assert sum(len(s) for s in segments) >= 29  # (26 before: the right foot's markers were in no segment)
    for seg in learned.segments:
        assert np.nanmax(seg.spread_mm) < 6.0
