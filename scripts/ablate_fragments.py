"""The paper's fragment ablation (Tab. 3) on the procedural objects: n in {1, 16, 64} surface fragments, with and
without the regressed fragment coordinates (without: the 3D point of a correspondence is its fragment's centre).

Each n trains ``configs/demo.yaml`` with ``--data.num_fragments n`` for the same budget (the demo's 20 minutes of
training, ``trainer.max_time``, unless ``-- --trainer.max_time ...`` says otherwise), in ``OUT/n{n}``, reusing a
finished training as ``scripts/demo.py`` does; the config's own n reuses the model ``make demo`` trained
(``--demo-out``) when its settings are the same. Each trained network is then evaluated on the demo's test set
twice, with and without regression. Printed (and written to ``OUT/ablation.json`` and ``OUT/ablation.md``): AR
and its three parts, AR of the symmetric and of the other objects (mean of per-object AR), correspondences per
(image, object) estimate, fitting iterations per estimate, and seconds per image of the correspondences and the
fitting.

    python scripts/ablate_fragments.py [--out outputs/ablation] [--fragments 1 16 64] [-- extra epos arguments]

The paper's expectations (LM-O/T-LESS/YCB-V): n > 1 beats n = 1 (direct coordinate regression), most on the
symmetric objects; with n > 1, regression beats fragment centres; n = 1 without regression has no pose at all
(every correspondence goes to the same 3D point).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import yaml

from epos_lightning.data.synthesize import DEMO_TEST_SET
from epos_lightning.errors import run_command
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.pipeline import make_test_set, predict_and_score, train
from epos_lightning.utils import atomic_path, read_json, settings_digest, split_extra_args, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
TEST_SET = DEMO_TEST_SET


def group_ar(scores: dict) -> tuple[float | None, float | None]:
    """Mean per-object AR of the symmetric objects and of the others."""
    symmetric = {m.obj_id for m in procedural_objects() if len(m.symmetry_transformations()[0]) > 1}
    rows = scores["per_object"]
    def mean(ids):
        vals = [rows[o]["ar"] for o in ids if rows[o]["ar"] is not None]
        return float(np.mean(vals)) if vals else None
    return mean([o for o in rows if int(o) in symmetric]), mean([o for o in rows if int(o) not in symmetric])


def fmt(x: float | None, scale: float = 100.0, digits: int = 1) -> str:
    return "n/a" if x is None else f"{scale * x:.{digits}f}"


def table(rows: list[dict]) -> str:
    head = ("| n | regression | AR | AR_VSD | AR_MSSD | AR_MSPD | AR sym. | AR other | corr. per est. | "
            "iterations | s/img corr. | s/img fitting |")
    lines = [head, "|" + "|".join(["---:"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        s = r["scores"]
        lines.append(f"| {r['n']} | {'yes' if r['regression'] else 'no (centres)'} | {fmt(s['ar'])} | "
                     f"{fmt(s['ar_vsd'])} | {fmt(s['ar_mssd'])} | {fmt(s['ar_mspd'])} | {fmt(r['ar_symmetric'])} | "
                     f"{fmt(r['ar_other'])} | {r['correspondences']:.0f} | {r['iterations']:.0f} | "
                     f"{r['seconds_correspondences']:.3f} | {r['seconds_fitting']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, extra = split_extra_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "ablation")
    p.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"))
    p.add_argument("--fragments", type=int, nargs="+", default=[1, 16, 64])
    p.add_argument("--demo-out", type=Path, default=ROOT / "outputs" / "demo",
                   help="where make demo left its model (reused for the config's own n)")
    a = p.parse_args(own)
    sys.argv[1:] = []
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    bop_root = out / "procedural_bop"
    make_test_set(bop_root, False, TEST_SET)
    config_text = Path(a.config).read_text()
    config_n = yaml.safe_load(config_text)["data"]["num_fragments"]
    demo_state_path = a.demo_out / "demo_state.json"
    demo_trained = read_json(demo_state_path).get("train", {}) if demo_state_path.is_file() else {}
    rows = []
    for n in a.fragments:
        run = out / f"n{n}"
        state_path = run / "demo_state.json"
        state = read_json(state_path) if state_path.is_file() else {}
        # The config's own n is the demo's training: no override, so the same settings digest.
        run_extra = [*extra] if n == config_n else [*extra, "--data.num_fragments", str(n)]
        if n == config_n and demo_trained.get("digest") == settings_digest(config_text, run_extra):
            state["train"] = demo_trained
        trained = train(a.config, run, run_extra, state)
        for regression in (True, False):
            key = f"results_regression_{regression}"
            res = state.get(key)
            if not res or res.get("checkpoint") != trained["checkpoint"]:
                res = predict_and_score(a.config, run / f"results_regression_{regression}", bop_root,
                                        [*run_extra, "--model.use_regression", str(regression).lower()],
                                        trained, names={m.obj_id: m.name for m in procedural_objects()})
                state[key] = res
                write_json_atomic(state_path, state)
            ar_sym, ar_other = group_ar(res["scores"])
            rows.append({"n": n, "regression": regression, "steps": trained["steps"],
                         "train_images_per_s": trained["images_per_s"], "scores": res["scores"],
                         "ar_symmetric": ar_sym, "ar_other": ar_other,
                         "correspondences": res["correspondences_per_estimate"],
                         "iterations": res["iterations_per_estimate"],
                         "seconds_correspondences": res["seconds_per_image"]["correspondences"],
                         "seconds_fitting": res["seconds_per_image"]["fitting"]})
    text = table(rows)
    steps = sorted({r["steps"] for r in rows})
    write_json_atomic(out / "ablation.json", {"rows": rows, "steps": steps})
    with atomic_path(out / "ablation.md") as tmp:
        Path(tmp).write_text(text + "\n")
    print(f"\nfragment ablation, {steps} training steps per network, test set {bop_root}\n{text}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
