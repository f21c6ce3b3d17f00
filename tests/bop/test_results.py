"""BOP19 results CSV: exact format, round trip, and the checks of the toolkit's checker with line numbers."""

import numpy as np
import pytest

from epos_lightning.bop import PoseEstimate, read_results_csv, result_filename, write_results_csv


def _est(scene=1, im=2, obj=3, score=0.5, time=0.25, seed=0):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return PoseEstimate(scene, im, obj, score, q * np.sign(np.linalg.det(q)), rng.normal(size=3) * 100, time)


def test_round_trip_exact(tmp_path):
    ests = [_est(seed=i, obj=i + 1) for i in range(4)] + [_est(im=7, time=0.5)]
    p = tmp_path / "eposlightning_procedural-test.csv"
    write_results_csv(p, ests)
    lines = p.read_text().split("\n")
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    f = lines[1].split(",")
    assert len(f) == 7 and len(f[4].split()) == 9 and len(f[5].split()) == 3
    back = read_results_csv(p, known_obj_ids={1, 2, 3, 4})
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        np.testing.assert_array_equal(a.R_m2c, b.R_m2c)  # repr() keeps every bit
        np.testing.assert_array_equal(a.t_m2c, b.t_m2c)


def test_row_major_rotation(tmp_path):
    R = np.arange(9, dtype=float).reshape(3, 3)
    write_results_csv(tmp_path / "r.csv", [PoseEstimate(1, 1, 1, 1.0, R, np.array([1.0, 2, 3]), 1.0)])
    line = (tmp_path / "r.csv").read_text().split("\n")[1]
    assert line.split(",")[4] == "0.0 1.0 2.0 3.0 4.0 5.0 6.0 7.0 8.0"


def test_writer_refuses_bad_estimates_and_writes_nothing(tmp_path):
    p = tmp_path / "r.csv"
    bad = _est()
    bad.t_m2c = np.array([np.nan, 0, 1])
    with pytest.raises(ValueError, match="non-finite"):
        write_results_csv(p, [_est(), bad])
    with pytest.raises(ValueError, match="inconsistent times"):
        write_results_csv(p, [_est(time=0.1), _est(obj=5, time=0.2)])
    assert not p.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("body, match", [
    ("scene,im,obj,score,R,t,time\n", "line 1: wrong header"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 100\n", "line 1: expected 7"),
    ("scene_id,im_id,obj_id,score,R,t,time\n1,2,x,0.5,1 0 0 0 1 0 0 0 1,0 0 100,1\n", "line 2: .*integers"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0,0 0 100,1\n", "line 1: R needs 9"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 100,1\n", "line 1: t needs 3"),
    ("1,2,3,nan,1 0 0 0 1 0 0 0 1,0 0 100,1\n", "line 1: non-finite"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 100,1\n1,2,4,0.5,1 0 0 0 1 0 0 0 1,0 0 100,2\n", "line 2: .*inconsistent times"),
    ("1,2,99,0.5,1 0 0 0 1 0 0 0 1,0 0 100,1\n", "line 1: unknown obj_id 99"),
    ("", "empty file"),
    ("1,2,3,0.5,1 0 0 0 1 0 0 0 -1,0 0 100,1\n", "line 1: R: not a proper rotation"),  # a reflection
    ("1,2,3,0.5,1 0 0 0 2 0 0 0 1,0 0 100,1\n", "line 1: R: not a proper rotation"),  # not orthonormal
])
def test_reader_rejects_bad_files(tmp_path, body, match):
    p = tmp_path / "r.csv"
    p.write_text(body)
    with pytest.raises(ValueError, match=match):
        read_results_csv(p, known_obj_ids={3, 4})


def test_header_alone_is_a_file_without_estimates(tmp_path):
    p = tmp_path / "r.csv"
    write_results_csv(p, [])
    assert p.read_text().splitlines() == ["scene_id,im_id,obj_id,score,R,t,time"]
    assert read_results_csv(p) == []


def test_times_within_a_millisecond_are_consistent(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 100,1.0\n1,2,4,0.5,1 0 0 0 1 0 0 0 1,0 0 100,1.0005\n")
    assert len(read_results_csv(p)) == 2


def test_result_filename():
    assert result_filename("eposlightning", "lmo") == "eposlightning_lmo-test.csv"
    assert result_filename("epos", "tless", "test", "primesense") == "epos_tless-test-primesense.csv"
    for bad in ("epos_l", "epos-l", ""):
        with pytest.raises(ValueError, match="method"):
            result_filename(bad, "lmo")
