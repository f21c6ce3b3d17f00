"""The shipped configs parse through ``epos fit``, and each dataset overlay on ``configs/paper.yaml`` changes exactly
the settings it names (the composed config against the base alone, compared key by key)."""

import sys
from pathlib import Path

import pytest
import yaml

from epos_lightning.cli import run_cli

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
BASE = CONFIGS / "paper.yaml"
OVERLAYS = ["lmo.yaml", "tless.yaml", "ycbv.yaml"]
STANDALONE = ["demo.yaml", "own_objects.yaml", "lmo_synth.yaml", "paper.yaml"]


@pytest.fixture(autouse=True)
def _no_pytest_argv(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["epos"])


def composed(capsys, *files: Path) -> dict:
    """The full config ``epos fit -c F1 -c F2 ... --print_config`` prints."""
    args = ["fit"]
    for f in files:
        args += ["-c", str(f)]
    with pytest.raises(SystemExit) as stop:
        run_cli([*args, "--print_config"])
    assert stop.value.code in (0, None)
    return yaml.safe_load(capsys.readouterr().out)


def leaves(tree, prefix=()) -> dict[tuple, object]:
    """Flatten nested dicts to {key path: value}; lists stay values."""
    if not isinstance(tree, dict):
        return {prefix: tree}
    out = {}
    for k, v in tree.items():
        out.update(leaves(v, (*prefix, k)))
    return out


def test_every_shipped_config_is_covered():
    shipped = sorted(p.name for p in CONFIGS.glob("*.yaml"))
    assert shipped == sorted(STANDALONE + OVERLAYS)


@pytest.mark.parametrize("name", STANDALONE)
def test_standalone_configs_parse(capsys, name):
    config = composed(capsys, CONFIGS / name)
    assert config["data"]["num_fragments"] >= 1 and config["model"]["backbone"]
    checkpoints = [c["class_path"] for c in config["trainer"]["callbacks"] if c["class_path"].endswith("Checkpoint")]
    # last.ckpt is the final step's (LastCheckpoint); a ModelCheckpoint, if any, stays the trainer's first
    # checkpoint callback, the one `--ckpt_path best` asks
    assert checkpoints[-1] == "epos_lightning.lit.callbacks.LastCheckpoint"


@pytest.mark.parametrize("name", OVERLAYS)
def test_overlay_changes_exactly_what_it_names(capsys, name):
    base = leaves(composed(capsys, BASE))
    full = leaves(composed(capsys, BASE, CONFIGS / name))
    named = leaves(yaml.safe_load((CONFIGS / name).read_text()))
    assert set(full) == set(base)
    changed = {k for k in full if full[k] != base[k]}
    assert changed and changed <= set(named), f"{name} changes {changed - set(named)} without naming them"
    for key, value in named.items():
        assert full[key] == value, f"{name}: {'.'.join(key)} is {full[key]!r}, the overlay says {value!r}"
    # the paper's settings come through untouched
    assert full[("data", "num_fragments")] == 64 and full[("model", "optimizer", "class_path")] == "torch.optim.SGD"
