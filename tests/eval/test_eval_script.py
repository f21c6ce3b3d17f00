"""End to end: scripts/eval_bop.py on a small generated BOP dataset (GT poses score AR = 1; known perturbations give
the recalls computed by hand; bad results files are rejected naming the line) and the depth-free LM-O case."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from epos_lightning.bop import BopDataset, PoseEstimate, read_results_csv, write_results_csv
from epos_lightning.eval import CORRECT_THS, MSPD_THS_PX, VSD_TAUS, evaluate_bop19, valid_gt_mask

pytestmark = pytest.mark.render

_SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "eval_bop.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("eval_bop_script", _SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


eval_bop = _load_script()


@pytest.fixture(scope="module")
def bop_dir(tmp_path_factory) -> Path:
    from epos_lightning.data.synthesize import write_bop_dataset
    from epos_lightning.objects.procedural import procedural_objects

    out = tmp_path_factory.mktemp("bop") / "synth"
    return write_bop_dataset(out, procedural_objects(), num_scenes=1, images_per_scene=3,
                             instances_per_image=(3, 5), width=320, height=240, distance_mm=(900.0, 1100.0), seed=0)


def _gt_estimates(ds: BopDataset, score_by_visib: bool = True) -> list[PoseEstimate]:
    out = []
    for k in ds.image_keys:
        for g, info in zip(ds.gt(k), ds.gt_info(k)):
            out.append(PoseEstimate(k.scene_id, k.im_id, g["obj_id"], info["visib_fract"] if score_by_visib else 1.0,
                                    g["cam_R_m2c"], g["cam_t_m2c"], 0.25))
    return out


def _run(results: Path, dataset: Path, *extra: str) -> tuple[int, dict | None]:
    rc = eval_bop.main(["--results", str(results), "--dataset", str(dataset), *extra])
    p = eval_bop.scores_path(results)
    return rc, (json.loads(p.read_text()) if p.is_file() else None)


def test_gt_poses_score_ar_one(bop_dir, tmp_path, capsys):
    ds = BopDataset(bop_dir)
    csv = tmp_path / "gt_synth-test.csv"
    write_results_csv(csv, _gt_estimates(ds))
    rc, scores = _run(csv, bop_dir)
    assert rc == 0
    assert scores["ar"] == 1.0 and scores["ar_vsd"] == 1.0 and scores["ar_mssd"] == 1.0 and scores["ar_mspd"] == 1.0
    assert scores["errors_computed"] == ["vsd", "mssd", "mspd"]
    assert scores["counts"]["targets"] == sum(t["inst_count"] for t in ds.targets)
    assert scores["average_time_per_image"] == pytest.approx(0.25)
    assert np.array(scores["recalls"]["vsd"]["recalls"]).shape == (10, 10)
    out = capsys.readouterr().out
    assert "AR_MSPD" in out and "obj_id" in out


def test_gt_poses_with_equal_scores_lose_hidden_duplicates_as_the_toolkit(bop_dir):
    """All GT poses at score 1: per target, the first inst_count instances in file order are kept, so a barely
    visible instance listed before a visible one of the same object pushes the visible one out."""
    ds = BopDataset(bop_dir)
    targets = {}
    for t in ds.targets:
        targets.setdefault((t["scene_id"], t["im_id"]), {})[t["obj_id"]] = t["inst_count"]
    matched = total = 0
    for k in ds.image_keys:
        gts, infos = ds.gt(k), ds.gt_info(k)
        tg = targets.get((k.scene_id, k.im_id), {})
        valid = valid_gt_mask([g["obj_id"] for g in gts], [i["visib_fract"] for i in infos], tg)
        total += int(valid.sum())
        for o, n in tg.items():
            first_n = [i for i, g in enumerate(gts) if g["obj_id"] == o][:n]
            matched += sum(bool(valid[i]) for i in first_n)
    s = evaluate_bop19(ds, _gt_estimates(ds, score_by_visib=False), error_types=("mssd", "mspd"))
    assert s.num_targets == total
    assert s.ar_mssd == pytest.approx(matched / total) and s.ar_mspd == pytest.approx(matched / total)


def _identity_mspd(model, R, t_est, t_gt, K) -> float:
    X = model.vertices @ R.T
    pe, pg = (X + t_est) @ K.T, (X + t_gt) @ K.T
    return float(np.linalg.norm(pe[:, :2] / pe[:, 2:] - pg[:, :2] / pg[:, 2:], axis=1).max())


def test_known_perturbations_give_the_hand_computed_recalls(bop_dir, tmp_path):
    """Three valid GT instances perturbed: one moved 1 m aside (fails everything), two moved away from the camera
    along the ray through their centre by 0.06 and 0.11 diameters.

    By hand, for a translation by delta along the ray: MSSD = delta (passes thresholds > delta / diameter); the
    projections move by less than 5 px at 640 px width (checked below from the vertices: MSPD passes all); VSD
    distances grow by ~delta, so VSD fails every theta for tau * diameter <= delta and passes every theta for the
    taus above (0.06 -> taus >= 0.10; 0.11 -> taus >= 0.15). Untouched GT poses pass everything.
    """
    ds = BopDataset(bop_dir)
    models = {m.obj_id: m for m in ds.load_models(evaluation=True)}
    targets = {}
    for t in ds.targets:
        targets.setdefault((t["scene_id"], t["im_id"]), {})[t["obj_id"]] = t["inst_count"]
    valid = []
    for k in ds.image_keys:
        gts, infos = ds.gt(k), ds.gt_info(k)
        v = valid_gt_mask([g["obj_id"] for g in gts], [i["visib_fract"] for i in infos],
                          targets.get((k.scene_id, k.im_id), {}))
        valid += [(k, i) for i in np.nonzero(v)[0]]
    n = len(valid)
    chosen = {valid[0]: "far", valid[n // 2]: 0.06, valid[-1]: 0.11}
    ests = []
    for k in ds.image_keys:
        for i, (g, info) in enumerate(zip(ds.gt(k), ds.gt_info(k))):
            t = np.array(g["cam_t_m2c"], dtype=float)
            kind = chosen.get((k, i))
            m = models[g["obj_id"]]
            if kind == "far":
                t_est = t + [1000.0, 0.0, 0.0]
            elif kind is not None:
                t_est = t + kind * m.diameter * t / np.linalg.norm(t)
                # hand check of the MSPD claim: with the identity symmetry alone (an upper bound) < 5 px at 640
                assert _identity_mspd(m, g["cam_R_m2c"], t_est, t, ds.K(k)) * 640 / 320 < 5.0
            else:
                t_est = t
            ests.append(PoseEstimate(k.scene_id, k.im_id, g["obj_id"], info["visib_fract"], g["cam_R_m2c"], t_est,
                                     0.5))
    csv = tmp_path / "perturbed_synth-test.csv"
    write_results_csv(csv, ests)
    rc, scores = _run(csv, bop_dir)
    assert rc == 0
    exp_mssd = [(n - 3 + int(0.06 < th) + int(0.11 < th)) / n for th in CORRECT_THS]
    exp_mspd = [(n - 1) / n for _ in MSPD_THS_PX]
    exp_vsd = [[(n - 3 + int(tau > 0.06 * 1.2) + int(tau > 0.11 * 1.2)) / n for _ in CORRECT_THS] for tau in VSD_TAUS]
    np.testing.assert_allclose(scores["recalls"]["mssd"]["recalls"], exp_mssd, atol=1e-12)
    np.testing.assert_allclose(scores["recalls"]["mspd"]["recalls"], exp_mspd, atol=1e-12)
    np.testing.assert_allclose(scores["recalls"]["vsd"]["recalls"], exp_vsd, atol=1e-12)
    assert scores["ar_mssd"] == pytest.approx(np.mean(exp_mssd))
    assert scores["ar"] == pytest.approx((np.mean(exp_mssd) + np.mean(exp_mspd) + np.mean(exp_vsd)) / 3)


@pytest.mark.parametrize("bad, message", [
    ("scene,im,obj,score,R,t,time", "line 1: wrong header"),
    ("1,0,{o},0.5,1 0 0 0 1 0 0 0 1,0 0 900,0.1,extra", "line 2: expected 7"),
    ("1,0,{o},nan,1 0 0 0 1 0 0 0 1,0 0 900,0.1", "line 2: non-finite"),
    ("1,0,99,0.5,1 0 0 0 1 0 0 0 1,0 0 900,0.1", "line 2: unknown obj_id 99"),
    ("1,0,{o},0.5,1 0 0 0 1 0 0 0,0 0 900,0.1", "line 2: R needs 9"),
    ("1,0,{o},0.5,1 0 0 0 1 0 0 0 1,0 0 900,0.2", "inconsistent times"),
])
def test_bad_results_files_are_rejected(bop_dir, tmp_path, capsys, bad, message):
    ds = BopDataset(bop_dir)
    o = ds.gt(ds.image_keys[0])[0]["obj_id"]
    good = f"1,0,{o},0.5,1 0 0 0 1 0 0 0 1,0 0 900,0.1"
    if bad.startswith("scene"):
        text = bad + "\n" + good
    else:
        text = "scene_id,im_id,obj_id,score,R,t,time\n" + bad.format(o=o) + ("\n" + good if "0.2" in bad else "")
    csv = tmp_path / "bad_synth-test.csv"
    csv.write_text(text)
    rc, scores = _run(csv, bop_dir)
    assert rc == 2 and scores is None
    assert message in capsys.readouterr().err


def test_targets_file_option(bop_dir, tmp_path):
    ds = BopDataset(bop_dir)
    first = ds.targets[0]
    tfile = tmp_path / "targets.json"
    tfile.write_text(json.dumps([first]))
    csv = tmp_path / "gt_synth-test.csv"
    write_results_csv(csv, _gt_estimates(ds))
    rc, scores = _run(csv, bop_dir, "--targets", str(tfile))
    assert rc == 0 and scores["ar"] == 1.0 and scores["counts"]["images"] == 1
    assert scores["counts"]["targets"] == first["inst_count"]
    tfile.write_text(json.dumps([{**first, "obj_id": 42}]))
    rc, _ = _run(csv, bop_dir, "--targets", str(tfile))
    assert rc == 2


def test_lmo_depth_free_evaluation_of_gt(lmo_dev, tmp_path):
    ds = BopDataset(lmo_dev)
    s = evaluate_bop19(ds, _gt_estimates(ds))
    assert s.ar_mssd == 1.0 and s.ar_mspd == 1.0
    assert s.ar is None and s.ar_vsd is None and s.errors_computed == ("mssd", "mspd")
    assert any("VSD" in n and "depth" in n for n in s.notes)
    assert s.num_targets == sum(t["inst_count"] for t in ds.targets)
    csv = tmp_path / "gt_lmo-test.csv"
    write_results_csv(csv, _gt_estimates(ds))
    assert len(read_results_csv(csv)) == len(_gt_estimates(ds))
    rc, scores = _run(csv, lmo_dev)
    assert rc == 0 and scores["ar"] is None and scores["errors_computed"] == ["mssd", "mspd"]
    assert scores["ar_mssd"] == 1.0 and "needs depth" in " ".join(scores["notes"])
    with pytest.raises(ValueError, match="VSD needs depth"):
        evaluate_bop19(ds, _gt_estimates(ds), error_types=("vsd", "mssd", "mspd"))
