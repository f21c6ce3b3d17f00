"""The demo on the embedded default (the seven procedural objects), CPU only and offline, end to end.

    python scripts/demo.py [--out outputs/demo] [--config configs/demo.yaml] [--retrain] [--rebuild-test-set]
                           [--reevaluate] [-- extra `epos fit` arguments, e.g. --trainer.max_steps 50]

  1. writes a BOP-format test set rendered from the procedural objects (``OUT/procedural_bop``);
  2. trains ``configs/demo.yaml`` on synthetic scenes rendered on the fly (``epos fit``, progress bar with ETA,
     TensorBoard logs in ``OUT/lightning``), a fixed number of steps capped by ``trainer.max_time``;
  3. estimates the poses of the test set's BOP19 targets with the last checkpoint (``epos predict``: BOP19 CSV,
     one JSON per image, a PNG grid of overlays in ``OUT/results``);
  4. scores the CSV by the BOP19 protocol (VSD, MSSD, MSPD; AR) and prints the table: overall and per object,
     training images/s, and seconds per image of the network, the correspondences and the fitting.

Every step reuses what an earlier run left (``OUT/demo_state.json`` records what was done with which settings);
the flags redo a step and everything after it. The extra arguments after ``--`` go to ``epos fit`` and
``epos predict`` and are part of the settings a finished training is matched against.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from epos_lightning.data.synthesize import DEMO_TEST_SET
from epos_lightning.errors import run_command
from epos_lightning.objects.procedural import procedural_objects
from epos_lightning.pipeline import make_test_set, predict_and_score, report, train
from epos_lightning.utils import read_json, split_extra_args, write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
TEST_SET = DEMO_TEST_SET


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, extra = split_extra_args(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "outputs" / "demo")
    p.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"))
    p.add_argument("--rebuild-test-set", action="store_true", help="write the test set again (then re-score)")
    p.add_argument("--retrain", action="store_true", help="train again (then predict and score again)")
    p.add_argument("--reevaluate", action="store_true", help="predict and score again")
    a = p.parse_args(own)
    sys.argv[1:] = []  # LightningCLI gets its arguments from us; it warns when the command line has others too
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    state_path = out / "demo_state.json"
    state = read_json(state_path) if state_path.is_file() else {}
    bop_root = out / "procedural_bop"
    if make_test_set(bop_root, a.rebuild_test_set, TEST_SET):
        state.pop("results", None)
    if a.retrain:
        state.pop("train", None)
        state.pop("partial", None)
    trained = train(a.config, out, extra, state)
    res = state.get("results")
    if a.reevaluate or not res or res.get("checkpoint") != trained["checkpoint"] or not Path(res["csv"]).is_file():
        state["results"] = predict_and_score(a.config, out / "results", bop_root, extra, trained,
                                             names={m.obj_id: m.name for m in procedural_objects()})
        write_json_atomic(state_path, state)
    else:
        print("[3/4] [4/4] reusing the scores of this checkpoint (--reevaluate predicts and scores again)")
    print(report(state, out))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
