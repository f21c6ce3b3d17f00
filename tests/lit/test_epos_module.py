"""EposModule: a short Trainer fit on random tensors in the batch contract with TensorBoard (scalar and image tags
written), weight-decay parameter groups, the poly schedule, fragment sizes, and argument errors."""

from __future__ import annotations

import glob
import warnings
from functools import partial

import pytest
import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader, Dataset

from epos_lightning.lit import EposModule

M, N, H, W = 2, 4, 32, 48


class RandomEposData(Dataset):
    """Random samples in the data contract (at stride 4)."""

    def __init__(self, length: int = 4):
        self.length = length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed(idx)
        h, w = H // 4, W // 4
        obj_label = torch.randint(0, M + 1, (h, w), generator=g)
        obj_label[0, 0] = 255
        return {
            "image": torch.rand(3, H, W, generator=g),
            "K": torch.tensor([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]),
            "obj_label": obj_label,
            "frag_label": torch.randint(0, N, (h, w), generator=g),
            "frag_coords": torch.rand(h, w, 3, generator=g) - 0.5,
            "gt_obj": torch.tensor([0, -1]),
            "gt_R": torch.eye(3).expand(2, 3, 3).clone(),
            "gt_t": torch.tensor([[0.0, 0.0, 500.0], [0.0, 0.0, 0.0]]),
            "gt_valid": torch.tensor([True, False]),
        }


def _module(**kwargs) -> EposModule:
    return EposModule(num_objects=M, num_fragments=N, backbone="mobilenet_v3_large", **kwargs)


def test_fit_writes_tensorboard_scalars_and_images(tmp_path):
    from lightning.pytorch import Trainer
    from lightning.pytorch.loggers import TensorBoardLogger
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    torch.manual_seed(0)
    model = _module(optimizer=partial(torch.optim.AdamW, lr=1e-3), log_images_every_n_steps=2, freeze_bn=True,
                    fragment_sizes=torch.full((M, N), 12.0))
    logger = TensorBoardLogger(tmp_path, name="epos", default_hp_metric=False)
    trainer = Trainer(max_steps=3, accelerator="cpu", logger=logger, log_every_n_steps=1, limit_val_batches=1,
                      enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                      num_sanity_val_steps=0)
    data = DataLoader(RandomEposData(6), batch_size=2)  # 3 steps = one epoch, then validation
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer.fit(model, train_dataloaders=data, val_dataloaders=DataLoader(RandomEposData(2), batch_size=2))
    assert not [w for w in caught if "in eval mode" in str(w.message)]  # the frozen batch norms are meant to be
    assert trainer.global_step == 3
    assert not any(m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))

    events = glob.glob(str(tmp_path / "epos" / "version_0" / "events.*"))
    assert events
    acc = EventAccumulator(events[0], size_guidance={"images": 0, "scalars": 0})
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    for stage in ("train", "val"):
        for name in ("loss", "loss_obj", "loss_frag", "loss_coord", "obj_iou", "frag_acc", "coord_err_mm"):
            assert f"{stage}/{name}" in scalars, (stage, name, scalars)
    assert "train/lr" in scalars
    lrs = [e.value for e in acc.Scalars("train/lr")]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] < lrs[0]
    images = set(acc.Tags()["images"])
    for stage in ("train", "val"):
        for tag in ("input", "obj_labels", "frag_labels", "coord_err"):
            assert f"{stage}/{tag}" in images, (stage, tag, images)
    assert all(torch.isfinite(torch.tensor(e.value)) for e in acc.Scalars("train/loss"))


def _fit_one_step(model: EposModule):
    from lightning.pytorch import Trainer

    trainer = Trainer(max_steps=1, accelerator="cpu", logger=False, enable_checkpointing=False,
                      enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0)
    trainer.fit(model, train_dataloaders=DataLoader(RandomEposData(2), batch_size=2))
    return trainer


def test_a_module_left_in_eval_mode_by_mistake_is_still_reported():
    """Oracle: Lightning's own warning. Only the frozen batch norms are silenced, not another module in eval mode."""
    model = _module(freeze_bn=True, fragment_sizes=torch.full((M, N), 12.0))
    model.net.aspp.eval()
    with pytest.warns(UserWarning, match="in eval mode at the start of training"):
        _fit_one_step(model)


@pytest.mark.parametrize("backbone", ["mobilenet_v3_large", "efficientnet_lite0"])
@pytest.mark.parametrize("freezing", [{"freeze_bn": True}, {"frozen_stages": 2}])
def test_batch_norms_frozen_on_purpose_are_not_reported(backbone, freezing):
    """Oracle: Lightning's own warning, for both backbone families (timm's BatchNormAct2d of EfficientNet-Lite holds
    its activation, which goes to eval mode with it) and both ways of freezing."""
    model = EposModule(num_objects=M, num_fragments=N, backbone=backbone, fragment_sizes=torch.full((M, N), 12.0),
                       **freezing)
    assert any(not m.training for m in model.modules())  # the frozen batch norms
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer = _fit_one_step(model)
    assert not [w for w in caught if "in eval mode" in str(w.message)]
    assert trainer.global_step == 1


def test_fast_dev_run_with_normalised_coordinate_error():
    from lightning.pytorch import Trainer

    model = _module(log_images_every_n_steps=1)  # DummyLogger under fast_dev_run: panels are skipped
    trainer = Trainer(fast_dev_run=1, accelerator="cpu", enable_progress_bar=False, enable_model_summary=False)
    data = DataLoader(RandomEposData(2), batch_size=2)
    trainer.fit(model, train_dataloaders=data, val_dataloaders=data)
    assert "val/coord_err_norm" in trainer.callback_metrics
    assert "val/coord_err_mm" not in trainer.callback_metrics


@pytest.mark.parametrize("native", [False, True])
def test_bf16_mixed_precision_trains_and_validates(monkeypatch, native):
    """``trainer.precision: bf16-mixed`` (on CPU here; the same autocast path as on a GPU) trains and validates, and
    warns that it is emulated exactly when the CPU has no native bfloat16 (stood in for either way)."""
    from lightning.pytorch import Trainer

    import epos_lightning.lit.module as module

    monkeypatch.setattr(module, "cpu_has_native_bf16", lambda: native)
    torch.manual_seed(0)
    model = _module(fragment_sizes=torch.full((M, N), 12.0))
    trainer = Trainer(fast_dev_run=2, accelerator="cpu", precision="bf16-mixed", enable_progress_bar=False,
                      enable_model_summary=False)
    data = DataLoader(RandomEposData(4), batch_size=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer.fit(model, train_dataloaders=data, val_dataloaders=data)
    emulated = [w for w in caught if "without native bfloat16" in str(w.message)]
    assert len(emulated) == (0 if native else 1)
    if not native:
        assert "trainer.precision: bf16-mixed" in str(emulated[0].message) and "32-true" in str(emulated[0].message)
    assert next(model.net.parameters()).dtype == torch.float32  # the weights stay float32, only compute is 16 bits
    for name in ("val/loss", "val/obj_iou", "val/coord_err_mm"):
        assert torch.isfinite(trainer.callback_metrics[name]), name


def test_float32_training_never_warns_of_bfloat16(monkeypatch):
    from lightning.pytorch import Trainer

    import epos_lightning.lit.module as module

    monkeypatch.setattr(module, "cpu_has_native_bf16", lambda: False)
    trainer = Trainer(fast_dev_run=1, accelerator="cpu", enable_progress_bar=False, enable_model_summary=False)
    data = DataLoader(RandomEposData(2), batch_size=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer.fit(_module(), train_dataloaders=data, val_dataloaders=data)
    assert not [w for w in caught if "bfloat16" in str(w.message)]


def test_weight_decay_groups_and_poly_schedule():
    model = _module(weight_decay=4e-5, max_steps=10, optimizer=partial(torch.optim.SGD, lr=1e-4, momentum=0.9))
    cfg = model.configure_optimizers()
    opt, sched = cfg["optimizer"], cfg["lr_scheduler"]["scheduler"]
    assert isinstance(opt, torch.optim.SGD) and opt.param_groups[0]["momentum"] == 0.9
    decay = {id(p) for p in opt.param_groups[0]["params"]}
    assert opt.param_groups[0]["weight_decay"] == 4e-5 and opt.param_groups[1]["weight_decay"] == 0.0
    net = model.net
    assert id(net.coord_head.weight) in decay and id(net.decoder[0][3].weight) in decay  # pointwise of separable
    assert id(net.coord_head.bias) not in decay and id(net.decoder[0][1].weight) not in decay
    depthwise = next(mod for mod in net.modules() if isinstance(mod, torch.nn.Conv2d) and mod.groups > 1)
    assert id(depthwise.weight) not in decay
    n_params = sum(len(g["params"]) for g in opt.param_groups)
    assert n_params == sum(1 for p in net.parameters() if p.requires_grad)
    lrs = []
    for _ in range(10):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    expected = [1e-4 * (1 - k / 10) ** 0.9 for k in range(10)]
    assert lrs == pytest.approx(expected, rel=1e-6)
    assert opt.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-12)
    assert isinstance(_module(max_steps=5).configure_optimizers()["optimizer"], torch.optim.Adam)  # the default


def test_head_lr_scale_gives_the_layers_outside_the_backbone_their_own_rate():
    """The backbone keeps the optimiser's rate, ASPP, decoder and heads get ``head_lr_scale`` times it, both follow
    the same poly decay, weight decay stays on conv weights only, and every trainable parameter is in one group."""
    model = _module(weight_decay=4e-5, max_steps=10, head_lr_scale=3.0, optimizer=partial(torch.optim.SGD, lr=1e-4))
    cfg = model.configure_optimizers()
    opt, sched = cfg["optimizer"], cfg["lr_scheduler"]["scheduler"]
    net = model.net
    backbone = {id(p) for p in net.backbone.parameters()}
    lr_of = {id(p): g["lr"] for g in opt.param_groups for p in g["params"]}
    decay_of = {id(p): g["weight_decay"] for g in opt.param_groups for p in g["params"]}
    trainable = [p for p in net.parameters() if p.requires_grad]
    assert sum(len(g["params"]) for g in opt.param_groups) == len(trainable) == len(lr_of)
    for p in trainable:
        assert lr_of[id(p)] == pytest.approx(1e-4 if id(p) in backbone else 3e-4), p.shape
    assert lr_of[id(net.coord_head.weight)] == pytest.approx(3e-4) and decay_of[id(net.coord_head.weight)] == 4e-5
    assert decay_of[id(net.decoder[0][1].weight)] == 0.0
    assert lr_of[id(net.aspp.project[0].weight)] == pytest.approx(3e-4)
    for _ in range(5):
        opt.step()
        sched.step()
    factor = (1 - 5 / 10) ** 0.9
    assert {round(g["lr"] / factor, 12) for g in opt.param_groups} == {1e-4, 3e-4}
    assert len(_module(max_steps=5).configure_optimizers()["optimizer"].param_groups) == 2  # scale 1: one rate
    for bad in (0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="head_lr_scale"):
            _module(head_lr_scale=bad)


def test_another_scheduler_replaces_the_poly_decay():
    model = _module(max_steps=10, warmup_steps=3, optimizer=partial(torch.optim.AdamW, lr=1e-2, weight_decay=0.5),
                    lr_scheduler=partial(torch.optim.lr_scheduler.StepLR, step_size=2, gamma=0.5))
    cfg = model.configure_optimizers()
    opt, sched = cfg["optimizer"], cfg["lr_scheduler"]["scheduler"]
    assert isinstance(opt, torch.optim.AdamW) and isinstance(sched, torch.optim.lr_scheduler.StepLR)
    assert [g["weight_decay"] for g in opt.param_groups] == [model.hparams.weight_decay, 0.0]  # the groups' own
    lrs = []
    for _ in range(6):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs == pytest.approx([1e-2, 1e-2, 5e-3, 5e-3, 2.5e-3, 2.5e-3])


def test_warm_up_then_poly_decay_ending_at_the_time_budget(monkeypatch):
    """Warm-up is linear to lr; with decay_by_time the decay's progress is the spent share of the trainer's
    max_time when that is ahead of the step count (the run then ends annealed whatever its speed)."""
    from datetime import timedelta
    from types import SimpleNamespace

    from lightning.pytorch.callbacks import Timer

    model = _module(max_steps=100, warmup_steps=4, poly_power=1.0)
    assert [model.lr_factor(k, 100) for k in range(4)] == pytest.approx([0.25, 0.5 * 0.99, 0.75 * 0.98, 0.97])
    assert model.lr_factor(50, 100) == pytest.approx(0.5)
    timer = Timer(duration=timedelta(seconds=100))
    monkeypatch.setattr(timer, "time_elapsed", lambda stage="train": 80.0)
    timed = _module(max_steps=100, poly_power=1.0, decay_by_time=True)
    timed._trainer = SimpleNamespace(callbacks=[timer])
    assert timed.lr_factor(10, 100) == pytest.approx(0.2)  # 80 % of the time spent, 10 % of the steps
    assert timed.lr_factor(90, 100) == pytest.approx(0.1)  # the steps are ahead
    model._trainer = SimpleNamespace(callbacks=[timer])
    assert model.lr_factor(10, 100) == pytest.approx(0.9)  # decay_by_time off: steps only
    untimed = _module(max_steps=100, poly_power=1.0, decay_by_time=True)
    untimed._trainer = SimpleNamespace(callbacks=[Timer(duration=None)])
    assert untimed.lr_factor(10, 100) == pytest.approx(0.9)  # no max_time: steps only
    with pytest.raises(ValueError, match="warmup_steps"):
        _module(warmup_steps=-1)


def test_bad_arguments_and_batch():
    with pytest.raises(ValueError, match="optimizer: expected a torch optimiser"):
        _module(optimizer="rmsprop")
    with pytest.raises(ValueError, match="lr_scheduler"):
        _module(lr_scheduler="cosine")
    with pytest.raises(ValueError, match="fragment_sizes"):
        _module(fragment_sizes=[[1.0] * N])
    with pytest.raises(ValueError, match="fragment_centers"):
        _module(fragment_centers=torch.zeros(M, N, 2))
    with pytest.raises(ValueError, match="backbone"):
        EposModule(num_objects=M, num_fragments=N, backbone="vgg16")
    model = _module()
    batch = torch.utils.data.default_collate([RandomEposData()[0]])
    batch["frag_label"] = batch["frag_label"][:, :-1]
    with pytest.raises(ValueError, match="frag_label"):
        model.training_step(batch, 0)
    hp = model.hparams
    assert hp.num_objects == M and hp.backbone == "mobilenet_v3_large" and "fragment_sizes" not in hp


def test_inference_forward_and_checkpoint_keeps_fragment_sizes(tmp_path):
    model = _module(fragment_sizes=[[float(k * N + j + 1) for j in range(N)] for k in range(M)],
                    fragment_centers=torch.randn(M, N, 3)).eval()
    with torch.no_grad():
        out = model(torch.rand(1, 3, H, W))
    assert out.frag_logits.shape[1] == N and out.index.shape[1] == 4
    path = tmp_path / "m.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams)}, path)
    fresh = _module()
    fresh.load_state_dict(torch.load(path, weights_only=True)["state_dict"])
    torch.testing.assert_close(fresh.fragment_sizes_mm, model.fragment_sizes_mm)
    torch.testing.assert_close(fresh.fragment_centers_mm, model.fragment_centers_mm)


def test_checkpoint_of_other_object_set_is_refused():
    model = _module()
    ckpt = {"hyper_parameters": {"num_objects": M + 1, "num_fragments": N, "backbone": "mobilenet_v3_large"}}
    with pytest.raises(ValueError, match="num_objects"):
        model.on_load_checkpoint(ckpt)
    model.on_load_checkpoint({"hyper_parameters": dict(model.hparams)})


class LinkedData(LightningDataModule):
    """Stand-in for EposDataModule's linked properties (tensors, as it exposes them)."""

    def __init__(self, m: int = 3, n: int = 5):
        super().__init__()
        self.m, self.n = m, n

    @property
    def num_objects(self) -> int:
        return self.m

    @property
    def num_fragments(self) -> int:
        return self.n

    @property
    def fragment_sizes(self) -> torch.Tensor:
        return torch.full((self.m, self.n), 7.0)

    @property
    def fragment_centers(self) -> torch.Tensor:
        return torch.ones(self.m, self.n, 3)


def test_lightning_cli_links_counts_and_fragment_tensors(monkeypatch):
    from lightning.pytorch.cli import LightningCLI

    class CLI(LightningCLI):
        def add_arguments_to_parser(self, parser):
            for name in ("num_objects", "num_fragments", "fragment_sizes", "fragment_centers"):
                parser.link_arguments(f"data.{name}", f"model.{name}", apply_on="instantiate")

    monkeypatch.setattr("sys.argv", ["epos"])
    cli = CLI(EposModule, LinkedData, run=False, save_config_callback=None,
              args=["--model.backbone=mobilenet_v3_large", "--trainer.accelerator=cpu", "--data.m=3"])
    assert cli.model.hparams.num_objects == 3 and cli.model.hparams.num_fragments == 5
    assert cli.model.fragment_sizes_mm.shape == (3, 5) and float(cli.model.fragment_sizes_mm[0, 0]) == 7.0
    assert cli.model.fragment_centers_mm.shape == (3, 5, 3)


def test_checkpoint_keeps_the_optimiser_as_class_path_and_init_args(tmp_path):
    """A module built with a partial of a torch optimiser writes {class_path, init_args} into its checkpoint (no
    pickled code), so the checkpoint loads with torch's safe loader and gives the same optimiser back."""
    from lightning.pytorch import Trainer

    model = _module(optimizer=partial(torch.optim.SGD, lr=0.1, momentum=0.5), max_steps=10)
    assert model.hparams.optimizer == {"class_path": "torch.optim.sgd.SGD", "init_args": {"lr": 0.1, "momentum": 0.5}}
    trainer = Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False)
    trainer.strategy.connect(model)
    trainer.save_checkpoint(tmp_path / "m.ckpt")
    loaded = EposModule.load_from_checkpoint(tmp_path / "m.ckpt")  # weights_only loading
    opt = loaded.configure_optimizers()["optimizer"]
    assert isinstance(opt, torch.optim.SGD) and opt.defaults["lr"] == 0.1 and opt.defaults["momentum"] == 0.5
    custom = _module(optimizer=lambda groups: torch.optim.Adam(groups, lr=5e-4))
    assert custom.hparams.optimizer is None  # kept as None: it loads with the default
    assert isinstance(_module(optimizer=None, max_steps=5).configure_optimizers()["optimizer"], torch.optim.Adam)
