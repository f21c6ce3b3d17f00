"""Diagnostics of the network (``inference.diagnostics``) and ``scripts/error_breakdown.py``.

On GT maps rendered from known poses (procedural objects, two instances of one object in an image, and one LM-O
development image with the symmetric eggbox and glue), oracle outputs must give IoU 1, fragment accuracy 1,
correct correspondences on every target instance and AR 1 from the fitter. Correctness of correspondences is
checked against a brute-force numpy loop written from the definition, the instance assignment against the
renderer's instance map, pixel counts against a numpy count, and a 10 px shift / a symmetry transformation of the
3D points must flip correctness as the definition says. The script runs end to end on a 1-step checkpoint.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from epos_lightning.eval import score_records, valid_gt_mask
from epos_lightning.eval.bop19 import Bop19Evaluator
from epos_lightning.inference import PoseEstimator, establish_correspondences
from epos_lightning.inference.diagnostics import (
    check_correspondences,
    instance_map_from_gt,
    network_outputs,
    pixel_counts,
    symmetric_reprojection_error_px,
)
from epos_lightning.inference.oracle import FixedOutputNet, oracle_output
from epos_lightning.objects import furthest_point_fragments
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.render import Instance, Renderer, render_gt_maps

pytestmark = pytest.mark.render
ROOT = Path(__file__).resolve().parents[2]
N_FRAG, STRIDE, I_MAX = 16, 4, 8


def _batch(models, frags, images: list[tuple[np.ndarray, list[Instance], np.ndarray | None]], width, height):
    """A batch dict like the datasets' from GT maps rendered here; also the renderer's instance maps."""
    renderer = Renderer([m.mesh for m in models])
    samples, inst_maps = [], []
    try:
        for n, (K, instances, visib) in enumerate(images):
            gt = render_gt_maps(renderer, K, instances, frags, width, height, STRIDE, 0.1, visib)
            gt_obj = torch.full((I_MAX,), -1, dtype=torch.int64)
            gt_R, gt_t, gt_visib = torch.eye(3).repeat(I_MAX, 1, 1), torch.zeros(I_MAX, 3), torch.zeros(I_MAX)
            counts = torch.zeros(len(models), dtype=torch.int64)
            for g, inst in enumerate(instances):
                gt_obj[g] = inst.obj_index
                gt_R[g] = torch.as_tensor(np.asarray(inst.R_m2c, dtype=np.float32))
                gt_t[g] = torch.as_tensor(np.asarray(inst.t_m2c, dtype=np.float32))
                gt_visib[g] = gt.visib_fract[g]
                counts[inst.obj_index] += int(gt.visib_fract[g] >= 0.1)
            samples.append({"image": torch.zeros(3, height, width), "K": torch.as_tensor(K, dtype=torch.float32),
                            "obj_label": gt.obj_label, "frag_label": gt.frag_label, "frag_coords": gt.frag_coords,
                            "gt_obj": gt_obj, "gt_R": gt_R, "gt_t": gt_t, "gt_valid": gt_obj >= 0,
                            "gt_visib": gt_visib, "scene_id": torch.tensor(1), "im_id": torch.tensor(n),
                            "depth_mm": torch.zeros(height, width), "has_depth": torch.tensor(False),
                            "target_counts": counts})
            inst_maps.append(gt.instance)
    finally:
        renderer.delete()
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}, torch.stack(inst_maps)


def _procedural_scene():
    models = procedural_objects(["lbracket", "box", "cylinder", "mug"])
    frags = [furthest_point_fragments(m.vertices, N_FRAG) for m in models]
    rot = trimesh.transformations.rotation_matrix
    W, H = 320, 240
    K = np.array([[286.2, 0.0, 159.5], [0.0, 286.8, 119.5], [0.0, 0.0, 1.0]])
    im0 = [Instance(0, rot(0.5, [1, 0.2, 0])[:3, :3], np.array([-90.0, -40.0, 520.0])),
           Instance(1, rot(0.9, [0.3, 1, 0.1])[:3, :3], np.array([30.0, -50.0, 560.0])),
           Instance(1, rot(-0.6, [1, 0, 0.4])[:3, :3], np.array([110.0, 60.0, 600.0])),  # a second box
           Instance(2, rot(1.2, [0.1, 0.4, 1])[:3, :3], np.array([-40.0, 70.0, 580.0]))]
    im1 = [Instance(3, rot(2.0, [0.5, 1, 0.2])[:3, :3], np.array([-50.0, 0.0, 500.0])),
           Instance(1, rot(0.3, [0, 0.2, 1])[:3, :3], np.array([70.0, 20.0, 520.0])),
           Instance(2, rot(-1.0, [1, 1, 0])[:3, :3], np.array([20.0, 10.0, 700.0]))]  # behind the others
    batch, inst = _batch(models, frags, [(K, im0, None), (K, im1, None)], W, H)
    return models, frags, batch, inst


def _lmo_scene(root: Path):
    from epos_lightning.bop import BopDataset
    from epos_lightning.objects.model import load_models

    ds = BopDataset(root, "test")
    models = load_models(root / "models")
    index = {m.obj_id: k for k, m in enumerate(models)}
    frags = [furthest_point_fragments(m.vertices, N_FRAG) for m in models]
    key = ds.image_keys[0]
    gts, infos = ds.gt(key), ds.gt_info(key)
    instances = [Instance(index[g["obj_id"]], g["cam_R_m2c"], g["cam_t_m2c"]) for g in gts]
    batch, inst = _batch(models, frags, [(ds.K(key), instances, np.array([i["visib_fract"] for i in infos]))],
                         640, 480)
    return models, frags, batch, inst


@pytest.fixture(scope="module", params=["procedural", "lmo_dev"])
def scene(request):
    if request.param == "lmo_dev":
        return _lmo_scene(request.getfixturevalue("lmo_dev"))
    return _procedural_scene()


def _symmetries(models):
    return [tuple(torch.as_tensor(a) for a in m.symmetry_transformations()) for m in models]


def _brute_force_error(x, u, R, t, K, sym_R, sym_t) -> float:
    """min over symmetries of |pi(K (R (R_s x + t_s) + t)) - u|, one correspondence at a time in numpy."""
    best = np.inf
    for Rs, ts in zip(sym_R, sym_t):
        p = K @ (R @ (Rs @ x + ts) + t)
        if p[2] > 0:
            best = min(best, float(np.linalg.norm(p[:2] / p[2] - u)))
    return best


def _centers_sizes(frags):
    return torch.stack([f.centers for f in frags]), torch.stack([f.sizes for f in frags])


def _oracle_correspondences(models, frags, batch):
    out = oracle_output(batch["obj_label"], batch["frag_label"], batch["frag_coords"], len(models), N_FRAG)
    centers, sizes = _centers_sizes(frags)
    return out, establish_correspondences(out, centers, sizes, STRIDE)


def _targets(batch):
    return [[(k, int(c)) for k, c in enumerate(counts.tolist()) if c > 0] for counts in batch["target_counts"]]


# ----------------------------------------------------------------------------------------------- (a) oracles


def test_oracle_outputs_are_perfect_at_every_level(scene):
    models, frags, batch, inst_rendered = scene
    m = len(models)
    out, corr = _oracle_correspondences(models, frags, batch)
    counts = pixel_counts(out, batch["obj_label"], batch["frag_label"])
    present = torch.bincount(batch["obj_label"].flatten(), minlength=m + 1)[1:] > 0
    assert present.sum() >= 3
    for values in (counts.iou(), counts.frag_acc(), counts.frag_acc_obj_ok()):
        assert torch.equal(values[present], torch.ones(int(present.sum()), dtype=torch.float64))
        assert torch.isnan(values[~present]).all()

    centers, sizes = _centers_sizes(frags)
    inst = instance_map_from_gt(batch["obj_label"], batch["frag_label"], batch["frag_coords"], centers, sizes,
                                batch["gt_obj"], batch["gt_R"], batch["gt_t"], batch["gt_valid"], batch["K"])
    assert torch.equal(inst, inst_rendered)  # the renderer's own instance ids, read back from the GT maps
    check = check_correspondences(corr, inst, batch["gt_obj"], batch["gt_R"], batch["gt_t"], batch["K"],
                                  _symmetries(models))
    # Not 0: LM-O's GT rotations are orthonormal only to ~2e-3 (obj 8) and the GT maps invert them by transposing.
    assert bool(check.correct.all()) and float(check.error_px.max()) < 0.2
    cells = torch.stack([torch.bincount(inst_rendered[b][inst_rendered[b] >= 0], minlength=I_MAX)
                         for b in range(len(inst_rendered))])
    assert torch.equal(check.correct_per_instance, cells)  # one correspondence per visible cell, all correct
    targets = _targets(batch)
    for b, tlist in enumerate(targets):
        valid = batch["gt_valid"][b]
        is_target = valid_gt_mask(batch["gt_obj"][b][valid].tolist(), batch["gt_visib"][b][valid].tolist(),
                                  dict(tlist))
        assert is_target.any()
        assert (check.correct_per_instance[b][valid][torch.from_numpy(is_target)] >= 6).all()


def test_oracle_correspondences_give_ar_one(scene):
    from epos_lightning.inference.oracle import oracle_net

    models, frags, batch, _ = scene
    centers, sizes = _centers_sizes(frags)
    targets = _targets(batch)
    est = PoseEstimator(oracle_net(batch, len(models), N_FRAG), centers, sizes)(
        batch["image"], batch["K"], targets)
    W = batch["image"].shape[-1]
    evaluator = Bop19Evaluator(models, im_width=W, error_types=("mssd", "mspd"))
    scores = score_records(evaluator.batch_records(batch, est, targets), ("mssd", "mspd"))
    assert scores.ar_mssd == 1.0 and scores.ar_mspd == 1.0
    # The independent definition: each target GT has an estimate of its object below the smallest thresholds,
    # MSSD (max surface distance, min over symmetries) < 0.05 diameter and MSPD < 5 px at 640 px width.
    for b, tlist in enumerate(targets):
        valid = batch["gt_valid"][b]
        gt_obj = batch["gt_obj"][b][valid]
        is_target = valid_gt_mask(gt_obj.tolist(), batch["gt_visib"][b][valid].tolist(), dict(tlist))
        K = batch["K"][b].double().numpy()
        for g in np.nonzero(is_target)[0]:
            k = int(gt_obj[g])
            mdl = models[k]
            pts = mdl.vertices[:: max(1, len(mdl.vertices) // 400)]
            sym_R, sym_t = mdl.symmetry_transformations()
            R_g, t_g = batch["gt_R"][b][valid][g].double().numpy(), batch["gt_t"][b][valid][g].double().numpy()
            best_sd, best_pd = np.inf, np.inf
            for e in ((est.image == b) & (est.obj == k)).nonzero().flatten().tolist():
                R_e, t_e = est.R_m2c[e].double().numpy(), est.t_m2c[e].double().numpy()
                p_e = pts @ R_e.T + t_e
                sd = pd = np.inf
                for Rs, ts in zip(sym_R, sym_t):
                    p_g = (pts @ Rs.T + ts) @ R_g.T + t_g
                    sd = min(sd, np.linalg.norm(p_e - p_g, axis=1).max())
                    uv_e, uv_g = p_e @ K.T, p_g @ K.T
                    pd = min(pd, np.linalg.norm(uv_e[:, :2] / uv_e[:, 2:] - uv_g[:, :2] / uv_g[:, 2:], axis=1).max())
                best_sd, best_pd = min(best_sd, sd), min(best_pd, pd)
            assert best_sd < 0.05 * mdl.diameter, (b, k, best_sd)
            assert best_pd * 640.0 / W < 5.0, (b, k, best_pd)


def test_pixel_counts_against_a_numpy_count(scene):
    from epos_lightning.model.deeplab import EposSparseOutput, foreground_index

    models, frags, batch, _ = scene
    m = len(models)
    gen = torch.Generator().manual_seed(0)
    oracle, _ = _oracle_correspondences(models, frags, batch)
    obj_label = batch["obj_label"].clone()
    obj_label[:, :2] = 255  # ignored rows: in no IoU, no foreground
    rows = foreground_index(obj_label, m)
    frag_logits = torch.randn(len(rows), N_FRAG, generator=gen)
    frag_logits[torch.arange(len(rows)), batch["frag_label"][rows[:, 0], rows[:, 2], rows[:, 3]]] += 1.5
    out = EposSparseOutput(obj_logits=torch.randn(oracle.obj_logits.shape, generator=gen) + 0.15 * oracle.obj_logits,
                           index=rows, frag_logits=frag_logits, frag_coords=torch.zeros(len(rows), N_FRAG, 3))
    counts = pixel_counts(out, obj_label, batch["frag_label"])
    gt, pred = obj_label.numpy(), out.obj_logits.argmax(1).numpy()
    fl = batch["frag_label"].numpy()
    pf = np.full(gt.shape, -1)
    pf[tuple(rows[:, [0, 2, 3]].T.numpy())] = out.frag_logits.argmax(1).numpy()
    for k in range(m):
        a, p = gt == k + 1, (pred == k + 1) & (gt != 255)
        assert int(counts.inter[k]) == (a & p).sum() and int(counts.union[k]) == (a | p).sum()
        assert int(counts.fg[k]) == a.sum() and int(counts.frag_correct[k]) == (a & (pf == fl)).sum()
        ok = a & (pred == k + 1)
        assert int(counts.fg_obj_ok[k]) == ok.sum() and int(counts.frag_correct_obj_ok[k]) == (ok & (pf == fl)).sum()


# ------------------------------------------------------------------------------ (b) shifts and symmetries


def test_shifted_correspondences_are_incorrect(scene):
    models, frags, batch, inst = scene
    _, corr = _oracle_correspondences(models, frags, batch)
    corr.points_2d = corr.points_2d + torch.tensor([10.0, 0.0])
    syms = _symmetries(models)
    check = check_correspondences(corr, inst, batch["gt_obj"], batch["gt_R"], batch["gt_t"], batch["K"], syms)
    plain = torch.tensor([len(syms[k][0]) == 1 for k in corr.obj.tolist()], dtype=torch.bool)
    assert plain.any()
    assert not bool(check.correct[plain].any())
    # The true point re-projects onto the old 2D point: 10 px from the shifted one (up to the 0.1 px of LM-O's
    # not quite orthonormal GT rotations, see above).
    assert torch.allclose(check.error_px[plain], torch.full_like(check.error_px[plain], 10.0), atol=0.2)
    assert bool((check.error_px <= 10.2).all())  # a symmetric counterpart can only be nearer
    assert int(check.correct_per_instance.sum()) == int(check.correct.sum())


def test_symmetric_counterparts_count_as_correct(scene):
    models, frags, batch, inst = scene
    _, corr = _oracle_correspondences(models, frags, batch)
    syms = _symmetries(models)
    sym_objects = [k for k in range(len(models)) if len(syms[k][0]) > 1 and bool((corr.obj == k).any())]
    assert sym_objects
    moved = 0
    for k in sym_objects:
        rows = (corr.obj == k).nonzero().flatten()
        s = 1 + len(syms[k][0]) // 3  # a transformation other than the identity
        R_s, t_s = syms[k][0][s].float(), syms[k][1][s].float()
        corr.points_3d[rows] = corr.points_3d[rows] @ R_s.T + t_s
        moved += len(rows)
    args = (inst, batch["gt_obj"], batch["gt_R"], batch["gt_t"], batch["K"])
    aware = check_correspondences(corr, *args, syms)
    sel = torch.isin(corr.obj, torch.tensor(sym_objects))
    assert bool(aware.correct[sel].all())
    identity = [(torch.eye(3)[None].double(), torch.zeros(1, 3).double())] * len(models)
    blind = check_correspondences(corr, *args, identity)
    assert float(blind.correct[sel].float().mean()) < 0.5, "without symmetries most moved points are off"
    # The definition, brute force in numpy, on a sample of the moved correspondences.
    flat = inst.reshape(len(inst), -1)
    for c in sel.nonzero().flatten()[:: max(1, moved // 60)].tolist():
        b, k = int(corr.batch[c]), int(corr.obj[c])
        g = int(flat[b, corr.pixel_id[c]])
        want = _brute_force_error(corr.points_3d[c].double().numpy(), corr.points_2d[c].double().numpy(),
                                  batch["gt_R"][b, g].double().numpy(), batch["gt_t"][b, g].double().numpy(),
                                  batch["K"][b].double().numpy(), syms[k][0].numpy(), syms[k][1].numpy())
        assert float(aware.error_px[c]) == pytest.approx(want, abs=1e-3)


# ------------------------------------------------------------------------------------------ small functions


def test_symmetric_reprojection_error_analytic(device, dtype):
    K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], dtype=dtype, device=device)
    x = torch.tensor([[10.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=dtype, device=device)
    u = torch.tensor([[330.0, 240.0], [323.0, 244.0]], dtype=dtype, device=device)
    R = torch.eye(3, dtype=dtype, device=device).expand(2, 3, 3)
    t = torch.tensor([[0.0, 0.0, 500.0], [0.0, 0.0, -500.0]], dtype=dtype, device=device)
    ident = (torch.eye(3, dtype=dtype, device=device)[None], torch.zeros(1, 3, dtype=dtype, device=device))
    err = symmetric_reprojection_error_px(u, x, R, t, K.expand(2, 3, 3), *ident)
    assert err.dtype == dtype and err.device.type == device.type
    assert float(err[0]) == pytest.approx(0.0, abs=1e-4) and torch.isinf(err[1])  # behind the camera
    # A 180-degree turn about z maps x to -x: u of the first row is then 20 px away, the minimum stays 0.
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=dtype, device=device))
    syms = (torch.stack([flip, torch.eye(3, dtype=dtype, device=device)]), torch.zeros(2, 3, dtype=dtype,
                                                                                    device=device))
    only_flip = (flip[None], torch.zeros(1, 3, dtype=dtype, device=device))
    assert float(symmetric_reprojection_error_px(u[:1], x[:1], R[:1], t[:1], K[None], *syms)[0]) < 1e-4
    assert float(symmetric_reprojection_error_px(u[:1], x[:1], R[:1], t[:1], K[None], *only_flip)[0]) == \
        pytest.approx(20.0, abs=1e-3)
    assert symmetric_reprojection_error_px(u[:0], x[:0], R[:0], t[:0], K[None][:0], *ident).shape == (0,)


def test_bad_inputs_name_the_argument():
    z = torch.zeros
    ident = (torch.eye(3)[None], z(1, 3))
    with pytest.raises(ValueError, match="points_3d"):
        symmetric_reprojection_error_px(z(4, 2), z(3, 3), z(4, 3, 3), z(4, 3), torch.eye(3).expand(4, 3, 3), *ident)
    with pytest.raises(ValueError, match="sym_t"):
        symmetric_reprojection_error_px(z(1, 2), z(1, 3), z(1, 3, 3), z(1, 3), torch.eye(3)[None], ident[0], z(2, 3))
    with pytest.raises(ValueError, match="frag_coords"):
        instance_map_from_gt(z(1, 4, 5, dtype=torch.int64), z(1, 4, 5, dtype=torch.int64), z(1, 4, 4, 3),
                             z(2, 3, 3), z(2, 3), z(1, 2, dtype=torch.int64), z(1, 2, 3, 3), z(1, 2, 3),
                             z(1, 2, dtype=torch.bool), torch.eye(3)[None])
    with pytest.raises(ValueError, match="tau_r_px"):
        from epos_lightning.inference import Correspondences

        e = torch.zeros(0, dtype=torch.int64)
        corr = Correspondences(e, e, e, e, z(0, 2), z(0, 3), z(0), z(0), z(0))
        check_correspondences(corr, z(1, 4, 5, dtype=torch.int64), z(1, 2, dtype=torch.int64), z(1, 2, 3, 3),
                              z(1, 2, 3), torch.eye(3)[None], [ident], tau_r_px=0.0)


def test_network_outputs_equal_the_two_entry_points_and_feed_the_estimator():
    from epos_lightning.model import EposNet

    torch.manual_seed(0)
    net = EposNet(3, 4, backbone="mobilenet_v3_large", weights=None).eval()
    images = torch.rand(2, 3, 48, 64)
    obj_label = torch.randint(0, 4, (2, 12, 16))
    outs = network_outputs(net, images, obj_label, tau_a=0.2)
    with torch.no_grad():
        infer, train = net.forward_infer(images, 0.2), net.forward_train(images, obj_label)
    for got, want in ((outs.infer, infer), (outs.gt, train)):
        assert torch.equal(got.index, want.index)
        assert torch.allclose(got.frag_logits, want.frag_logits, atol=1e-5)
        assert torch.allclose(got.frag_coords, want.frag_coords, atol=1e-5)
    with pytest.raises(ValueError, match="foreground_index"):
        pixel_counts(outs.infer, obj_label, obj_label)
    fixed = FixedOutputNet(outs.infer, 0.2)
    assert fixed.forward_infer(images, 0.2) is outs.infer
    with pytest.raises(ValueError, match="tau_a"):
        fixed.forward_infer(images, 0.1)
    with pytest.raises(ValueError, match="image"):
        fixed.forward_infer(images[:1], 0.2)


# ------------------------------------------------------------------------------------------- (c) the script


def test_script_end_to_end_on_a_one_step_checkpoint(tmp_path, monkeypatch, capsys, load_script):
    from PIL import Image

    from epos_lightning.cli import run_cli
    from epos_lightning.data.synthesize import write_bop_dataset

    monkeypatch.setattr(sys, "argv", ["error_breakdown.py"])
    tiny = ["--data.image_width", "64", "--data.image_height", "48", "--data.num_fragments", "4",
            "--data.batch_size", "2", "--data.num_workers", "0", "--data.fragment_cache_dir", str(tmp_path / "cache"),
            "--model.fit.max_iterations", "30"]
    cli = run_cli(["fit", "-c", str(ROOT / "configs" / "demo.yaml"), *tiny, "--trainer.max_steps", "1",
                   "--data.train_samples", "2", "--trainer.limit_val_batches", "0",
                   "--trainer.logger.init_args.save_dir", str(tmp_path / "logs")])
    ckpt = Path(cli.trainer.log_dir) / "checkpoints" / "last.ckpt"
    bop = write_bop_dataset(tmp_path / "bop", procedural_objects(), num_scenes=1, images_per_scene=2,
                            instances_per_image=(3, 4), width=128, height=96, distance_mm=(250, 350), seed=3)
    script = load_script("error_breakdown")
    out = tmp_path / "breakdown"
    with pytest.raises(SystemExit):
        script.main(["--ckpt", str(tmp_path / "missing.ckpt"), "--dataset", str(bop)])
    assert "--ckpt" in capsys.readouterr().err
    assert script.main(["--ckpt", str(ckpt), "--dataset", str(bop), "--out", str(out), "--device", "cpu", "--",
                        *tiny]) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "error_breakdown.json").read_text())
    labels = [r["label"] for r in report["rows"]]
    assert labels[-3:] == ["all", "symmetric", "other"] and len(labels) > 3
    md = (out / "error_breakdown.md").read_text()
    assert md in printed or md.strip() in printed
    for col in ("IoU", "frag acc|obj ok", "inst >=6 correct", "inst >=20 correct", "oracle AR_MSSD",
                "oracle AR_MSPD"):
        assert col in md
    rows = {r["label"]: r for r in report["rows"]}
    assert rows["all"]["targets"] == report["network_scores"]["counts"]["targets"]
    assert rows["all"]["targets"] == rows["symmetric"]["targets"] + rows["other"]["targets"]
    assert rows["all"]["ar_mssd"] == pytest.approx(report["network_scores"]["ar_mssd"], abs=1e-9)
    assert rows["all"]["oracle_ar_mspd"] == pytest.approx(report["oracle_scores"]["ar_mspd"], abs=1e-9)
    for r in report["rows"]:
        for key in ("iou", "frag_acc", "instances_ge6_correct", "ar_mssd", "oracle_ar_mssd"):
            assert r[key] is None or 0.0 <= r[key] <= 1.0, (r["label"], key, r[key])
    with Image.open(out / "error_breakdown_overlays.png") as im:
        assert im.size == (4 * 64, 48)  # both images, in a row of four
