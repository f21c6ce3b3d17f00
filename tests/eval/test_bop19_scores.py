"""BOP19 scoring on hand-built cases: valid GTs, the top-n cut, score ties, greedy matching, pooled recalls, AR."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from epos_lightning.eval import (
    CORRECT_THS,
    MSPD_THS_PX,
    VSD_TAUS,
    Bop19Evaluator,
    ImageRecord,
    match_greedy,
    score_records,
    top_n_estimates,
    valid_gt_mask,
)
from epos_lightning.objects.procedural import procedural_objects

INF = np.inf


def test_valid_gts_are_the_inst_count_most_visible():
    obj = [1, 1, 2, 1, 2]
    visib = [0.05, 0.9, 0.5, 0.9, 0.0]
    # obj 1: two targets -> the two with 0.9 (ties in GT order); obj 2: one target -> 0.5; the rest invalid
    assert valid_gt_mask(obj, visib, {1: 2, 2: 1}).tolist() == [False, True, True, True, False]
    assert valid_gt_mask(obj, visib, {1: 1}).tolist() == [False, True, False, False, False]  # first of the tie
    assert valid_gt_mask(obj, visib, {}).tolist() == [False] * 5


def test_top_n_cut_and_ties_keep_input_order():
    obj = [1, 1, 1, 2, 2, 3]
    score = [0.5, 0.9, 0.9, 0.1, 0.7, 1.0]
    # obj 1 (n = 2): the two 0.9s in input order; obj 2 (n = 1): 0.7; obj 3 is no target
    assert top_n_estimates(obj, score, {1: 2, 2: 1}).tolist() == [1, 2, 4]
    assert top_n_estimates(obj, score, {1: 1}).tolist() == [1]


def test_greedy_matching_strict_thresholds_ties_and_uniqueness():
    # 2 estimates (score order) x 3 GTs
    err = np.array([[0.30, 0.10, 0.10],
                    [0.05, 0.10, 0.40]])[:, :, None]
    valid = np.array([True, True, True])
    m = match_greedy(err, np.array([0.2]), valid)
    # est 0: GTs 1 and 2 tie at 0.10 -> the first (1); est 1: best unmatched is GT 0 (0.05)
    assert m.tolist() == [[1, 0, -1]]
    # strict: an error equal to the threshold does not match
    assert match_greedy(err, np.array([0.10]), valid).tolist() == [[1, -1, -1]]
    # invalid GTs are never matched
    # (est 0's only candidate GT 0 is at 0.30; est 1 takes it at 0.05)
    assert match_greedy(err, np.array([0.2]), np.array([True, False, False])).tolist() == [[1, -1, -1]]
    # greedy, not optimal: est 0 takes GT 0, est 1 gets nothing although a perfect assignment exists
    err2 = np.array([[0.01, 0.02], [0.03, 0.5]])[:, :, None]
    assert match_greedy(err2, np.array([0.1]), np.array([True, True])).tolist() == [[0, -1]]
    # several thresholds at once, NaN never matches
    err3 = np.array([[0.12, np.nan]])
    err3 = np.repeat(err3[:, :, None], 3, axis=2)
    assert match_greedy(err3, np.array([0.1, 0.15, 0.2]), np.array([True, True])).tolist() == [
        [-1, -1], [0, -1], [0, -1]]


def _record(scene, im, gt_obj, valid, est_obj, mssd, mspd, vsd=None, n_est=None):
    errors = {"mssd": np.asarray(mssd, dtype=float).reshape(len(est_obj), len(gt_obj)),
              "mspd": np.asarray(mspd, dtype=float).reshape(len(est_obj), len(gt_obj))}
    if vsd is not None:
        errors["vsd"] = np.asarray(vsd, dtype=float).reshape(len(est_obj), len(gt_obj), len(VSD_TAUS))
    return ImageRecord(scene_id=scene, im_id=im, gt_obj_ids=np.asarray(gt_obj), gt_valid=np.asarray(valid),
                       est_obj_ids=np.asarray(est_obj), est_scores=np.linspace(1, 0.5, len(est_obj)),
                       est_index=np.arange(len(est_obj)), errors=errors,
                       num_estimates=len(est_obj) if n_est is None else n_est)


def test_pooled_recalls_and_ar_by_hand():
    # image A: obj 1 twice (valid), obj 2 once (invalid, hidden); image B: obj 2 once valid, no estimate.
    a = _record(1, 0, [1, 1, 2], [True, True, False], [1, 1, 2],
                mssd=[[0.12, 0.90, INF], [0.80, 0.33, INF], [INF, INF, 0.0]],
                mspd=[[3.0, 99.0, INF], [99.0, 27.0, INF], [INF, INF, 0.0]])
    b = _record(1, 1, [2], [True], [], mssd=np.zeros((0, 1)), mspd=np.zeros((0, 1)))
    s = score_records([a, b])
    assert s.num_targets == 3 and s.num_images == 2 and s.per_object_targets == {1: 2, 2: 1}
    # MSSD: 0.12 passes th >= 0.15 (8 thresholds), 0.33 passes th >= 0.35 (4); the hidden GT does not count
    exp_mssd = [(int(th > 0.12) + int(th > 0.33)) / 3 for th in CORRECT_THS]
    np.testing.assert_allclose(s.scores["mssd"].recalls, exp_mssd)
    exp_mspd = [(int(th > 3.0) + int(th > 27.0)) / 3 for th in MSPD_THS_PX]
    np.testing.assert_allclose(s.scores["mspd"].recalls, exp_mspd)
    assert s.ar_mssd == pytest.approx(np.mean(exp_mssd)) and s.ar_mspd == pytest.approx(np.mean(exp_mspd))
    assert s.ar is None and s.ar_vsd is None and s.errors_computed == ("mssd", "mspd")
    assert any("VSD" in n for n in s.notes)
    assert s.scores["mssd"].per_object_recalls[2] == [0.0] * 10
    assert s.scores["mssd"].per_object_ar[1] == pytest.approx(np.mean(exp_mssd) * 3 / 2)
    # scoring gathered pieces equals scoring all (order of records is irrelevant), records pickle
    s2 = score_records(pickle.loads(pickle.dumps([b, a])))
    assert s2.to_dict() == s.to_dict()
    json.dumps(s.to_dict())
    with pytest.raises(ValueError, match="more than once"):
        score_records([a, a])


def test_vsd_grid_and_ar_as_mean_of_three():
    vsd = np.array([[[0.0] * 5 + [1.0] * 5]])  # passes every theta for the first 5 taus, none for the rest
    r = _record(2, 3, [1], [True], [1], mssd=[[0.0]], mspd=[[0.0]], vsd=vsd)
    s = score_records([r])
    assert np.array(s.scores["vsd"].recalls).shape == (10, 10)
    assert s.ar_vsd == pytest.approx(0.5) and s.ar_mssd == 1.0 and s.ar_mspd == 1.0
    assert s.ar == pytest.approx((0.5 + 1 + 1) / 3)
    vsd = np.full((1, 1, 10), 0.07)  # fails theta 0.05, passes the other 9, for every tau
    s = score_records([_record(2, 3, [1], [True], [1], mssd=[[0.0]], mspd=[[0.0]], vsd=vsd)])
    assert s.ar_vsd == pytest.approx(0.9)
    assert s.scores["vsd"].recalls[4] == [0.0] + [1.0] * 9


@pytest.fixture(scope="module")
def box_evaluator():
    models = procedural_objects(["lbracket", "box"])  # obj_id 1, 2
    return Bop19Evaluator(models, im_width=640, error_types=("mssd", "mspd"))


K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1.0]])
R0 = np.eye(3)


def _gt(ts):
    ts = np.asarray(ts, dtype=float)
    return np.repeat(R0[None], len(ts), 0), ts


def test_top_n_cut_lets_a_confident_wrong_estimate_push_out_a_correct_one(box_evaluator):
    gt_R, gt_t = _gt([[-100, 0, 800], [100, 0, 800]])
    wrong = [0, 300, 800]
    est_t = np.array([wrong, [-100, 0, 800], [100, 0, 800]], dtype=float)
    est_R = np.repeat(R0[None], 3, 0)
    args = dict(targets={1: 2}, gt_obj_ids=[1, 1], gt_R_m2c=gt_R, gt_t_m2c=gt_t, gt_visib_fract=[0.8, 0.9],
                est_obj_ids=[1, 1, 1], est_R_m2c=est_R, est_t_m2c=est_t, K=K)
    rec = box_evaluator.image_record(1, 0, est_scores=[0.9, 0.5, 0.4], **args)
    assert rec.est_index.tolist() == [0, 1]  # the correct estimate of GT 1 is cut
    assert box_evaluator.score([rec]).ar_mssd == pytest.approx(0.5)
    rec = box_evaluator.image_record(1, 0, est_scores=[0.1, 0.5, 0.4], **args)
    assert box_evaluator.score([rec]).ar_mssd == 1.0
    # score ties keep the input order: the wrong one (first) is kept with the first correct one
    rec = box_evaluator.image_record(1, 0, est_scores=[0.5, 0.5, 0.5], **args)
    assert rec.est_index.tolist() == [0, 1] and box_evaluator.score([rec]).ar_mspd == pytest.approx(0.5)


def test_errors_under_mixed_precision_autocast_equal_full_precision():
    """A float32 evaluator called inside a bfloat16 autocast (Lightning's ``bf16-mixed`` validation) computes its
    MSSD and MSPD as without it."""
    ev = Bop19Evaluator(procedural_objects(["lbracket"]), im_width=640, error_types=("mssd", "mspd"),
                        dtype=torch.float32)
    rng = np.random.default_rng(5)
    est_R = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(3)])
    est_R *= np.linalg.det(est_R)[:, None, None]
    gt_R, gt_t = _gt([[-10, 5, 700], [40, -20, 900]])
    args = dict(targets={1: 2}, gt_obj_ids=[1, 1], gt_R_m2c=gt_R, gt_t_m2c=gt_t, gt_visib_fract=[0.8, 0.9],
                est_obj_ids=[1, 1, 1], est_scores=[0.9, 0.8, 0.7], est_R_m2c=est_R,
                est_t_m2c=np.array([[-12, 4, 705], [41, -18, 890], [0, 0, 800]], dtype=float), K=K)
    plain = ev.image_record(1, 0, **args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = ev.image_record(1, 0, **args)
    for e in ("mssd", "mspd"):
        assert np.array_equal(plain.errors[e], mixed.errors[e]), e
        assert np.isfinite(np.diag(plain.errors[e])).all()  # each estimate near its GT (the rest: > diameter)


def test_barely_visible_gt_is_no_target_but_its_estimate_uses_a_slot(box_evaluator):
    """Two instances of obj 1, one with visib_fract 0.05: the target has inst_count 1 (only the visible one)."""
    gt_R, gt_t = _gt([[-100, 0, 800], [100, 0, 800]])
    args = dict(targets={1: 1}, gt_obj_ids=[1, 1], gt_R_m2c=gt_R, gt_t_m2c=gt_t, gt_visib_fract=[0.05, 0.7],
                est_obj_ids=[1, 1], est_R_m2c=gt_R, est_t_m2c=gt_t, K=K)
    rec = box_evaluator.image_record(1, 0, est_scores=[0.9, 0.8], **args)
    assert rec.gt_valid.tolist() == [False, True]
    s = box_evaluator.score([rec])
    assert s.num_targets == 1 and s.ar_mssd == 0.0  # the estimate of the hidden one took the only slot
    rec = box_evaluator.image_record(1, 0, est_scores=[0.8, 0.9], **args)
    assert box_evaluator.score([rec]).ar_mssd == 1.0


def test_estimates_of_other_objects_and_non_targets_are_ignored(box_evaluator):
    gt_R, gt_t = _gt([[0, 0, 800], [150, 0, 900]])
    est_R = np.repeat(R0[None], 3, 0)
    est_t = np.array([[150, 0, 900], [0, 0, 800], [0, 0, 800]], dtype=float)
    rec = box_evaluator.image_record(5, 7, {1: 1, 2: 1}, [1, 2], gt_R, gt_t, [1.0, 1.0], [1, 1, 2], [0.9, 0.8, 0.7],
                                     est_R, est_t, K)
    # obj 1's best estimate sits on obj 2's GT: it must not match it (another object); obj 2's estimate sits on
    # obj 1's GT: no match either.
    s = box_evaluator.score([rec])
    assert s.ar_mssd == 0.0 and s.num_estimates == 3 and s.num_estimates_used == 2


def test_bad_inputs_are_named(box_evaluator):
    gt_R, gt_t = _gt([[0, 0, 800]])
    with pytest.raises(ValueError, match="NaN"):
        box_evaluator.image_record(1, 0, {1: 1}, [1], gt_R, gt_t, [1.0], [1], [0.5], gt_R,
                                   np.array([[np.nan, 0, 800]]), K)
    with pytest.raises(ValueError, match="targets.*obj_id 9"):
        box_evaluator.image_record(1, 0, {9: 1}, [1], gt_R, gt_t, [1.0], [], [], [], [], K)
    with pytest.raises(ValueError, match="gt_visib_fract"):
        box_evaluator.image_record(1, 0, {1: 1}, [1], gt_R, gt_t, [1.0, 0.5], [], [], [], [], K)
    with pytest.raises(ValueError, match="depth_mm"):
        ev = Bop19Evaluator(procedural_objects(["lbracket"]), im_width=640)
        ev.image_record(1, 0, {1: 1}, [1], gt_R, gt_t, [1.0], [1], [0.5], gt_R, gt_t, K)
    with pytest.raises(ValueError, match="im_width"):
        Bop19Evaluator(procedural_objects(["lbracket"]), im_width=0)
    with pytest.raises(ValueError, match="error_types"):
        Bop19Evaluator(procedural_objects(["lbracket"]), im_width=640, error_types=("add",))


def test_mspd_is_scored_at_640_px_width():
    models = procedural_objects(["lbracket"])
    gt_R, gt_t = _gt([[0, 0, 800]])
    est_t = gt_t + [[0.0, 0.0, 0.0]]
    ev = Bop19Evaluator(models, im_width=320, error_types=("mspd",))
    # a shift that is 4 px at 320 px width counts as 8 px: fails the 5 px threshold only
    R = gt_R
    pts = models[0].vertices
    z_min = (pts @ R0.T + gt_t)[:, 2].min()
    dx = 4.0 * z_min / K[0, 0]
    rec = ev.image_record(1, 0, {1: 1}, [1], gt_R, gt_t, [1.0], [1], [1.0], R, est_t + [[dx, 0, 0]], K)
    assert rec.errors["mspd"][0, 0] == pytest.approx(8.0)
    assert ev.score([rec]).scores["mspd"].recalls == [0.0] + [1.0] * 9


def _gather_worker(rank: int, world: int, init: str, out_dir: str) -> None:
    import torch.distributed as dist

    from epos_lightning.eval import gather_records

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        # rank 0 scores image 0 (a hit), rank 1 image 1 (a miss) and a padded repeat of image 0
        hit = _record(1, 0, [1], [True], [1], mssd=[[0.0]], mspd=[[0.0]])
        miss = _record(1, 1, [1], [True], [1], mssd=[[INF]], mspd=[[INF]])
        mine = [hit] if rank == 0 else [miss, hit]
        s = score_records(gather_records(mine))
        (Path(out_dir) / f"{rank}.json").write_text(json.dumps(s.to_dict()))
    finally:
        dist.destroy_process_group()


@pytest.mark.ddp
def test_gather_records_across_two_processes(tmp_path):
    import socket

    import torch.multiprocessing as mp

    from epos_lightning.eval import gather_records

    assert len(gather_records([_record(1, 0, [1], [True], [], np.zeros((0, 1)), np.zeros((0, 1)))])) == 1
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    mp.spawn(_gather_worker, args=(2, f"tcp://127.0.0.1:{port}", str(tmp_path)), nprocs=2, join=True)
    a, b = (json.loads((tmp_path / f"{r}.json").read_text()) for r in (0, 1))
    assert a == b and a["ar_mssd"] == 0.5 and a["counts"]["images"] == 2
