"""``scripts/gpu_check.py`` without a GPU: it refuses to start on CUDA when none is visible, and ``--device cpu``
runs its steps through the real scripts (``--runslow``); the figures in its table are those of the steps' own
outputs."""

import re
from types import SimpleNamespace

import pytest
import torch


def test_refuses_without_cuda(tmp_path, load_script, capsys):
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is visible")
    gc = load_script("gpu_check")
    assert gc.main(["--out", str(tmp_path), "--steps", "fitter"]) == 2
    assert "no CUDA device" in capsys.readouterr().err
    assert not (tmp_path / "gpu_check.txt").exists()


@pytest.mark.parametrize("args, flag", [(["--steps", "fitter,egg"], "--steps"),
                                        (["--train-minutes", "0"], "--train-minutes"),
                                        (["--total-minutes", "-1"], "--total-minutes")])
def test_bad_arguments_name_the_flag(tmp_path, load_script, capsys, args, flag):
    gc = load_script("gpu_check")
    with pytest.raises(SystemExit):
        gc.main(["--out", str(tmp_path), "--device", "cpu", *args])
    assert flag in capsys.readouterr().err


def _log_row(log: str, name: str) -> list[str]:
    line = next(x for x in log.splitlines() if x.startswith(f"| {name} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_fitter_figures_read_the_benchmark_table(load_script, capsys):
    """A round trip through ``bench_fitting.py``'s own table printer: the ratio is PoseLib's CPU seconds over ours
    (wall seconds on CUDA, CPU seconds on the CPU), the accuracies are those printed."""
    gc, bf = load_script("gpu_check"), load_script("bench_fitting")
    ps = SimpleNamespace(name="public", corr=[0, 1], gt=[([0],), ([0],)])
    metrics = {"mspd10": 1.0, "mssd01": 0.9, "ar_mspd": 0.987, "ar_mssd": 0.876}
    bf.print_set(ps, [{"name": "poselib_400", "overall": dict(metrics, ar_mspd=0.993, ar_mssd=0.825),
                       "med": 0.002, "total": 2.4, "cpu": 2.4},
                      {"name": "ours_default_cpu", "overall": metrics, "med": float("nan"), "total": 0.7, "cpu": 1.2},
                      {"name": "ours_default_cuda", "overall": metrics, "med": float("nan"), "total": 0.3, "cpu": 0.3}])
    text = capsys.readouterr().out
    assert dict(gc.fitter_figures(text, "cpu"))["fitter throughput, ours cpu / PoseLib CPU (public set)"] == "2.0x"
    cuda = dict(gc.fitter_figures(text, "cuda"))
    assert cuda["fitter throughput, ours cuda / PoseLib CPU (public set)"] == "8.0x"
    assert cuda["  AR_MSPD / AR_MSSD, ours cuda"] == "0.987 / 0.876"
    assert cuda["  AR_MSPD / AR_MSSD, PoseLib"] == "0.993 / 0.825"
    assert "n/a" in gc.fitter_figures("no table", "cuda")[0][1]


@pytest.mark.slow
def test_fitter_step_on_cpu(tmp_path, load_script):
    """The fitter step runs ``bench_fitting.py`` on the public PnP set; the table's ratio and accuracies are the
    ones in the benchmark's own Markdown table (PoseLib's CPU seconds over ours)."""
    gc = load_script("gpu_check")
    assert gc.main(["--out", str(tmp_path), "--device", "cpu", "--steps", "fitter"]) == 0
    table = (tmp_path / "gpu_check.txt").read_text()
    log = (tmp_path / "fitter.log").read_text()
    ours, poselib = _log_row(log, "ours_default_cpu"), _log_row(log, "poselib_400")
    ratio = float(re.search(r"fitter throughput, ours cpu / PoseLib CPU \(public set\)\s+([\d.]+)x", table)[1])
    assert ratio == pytest.approx(float(poselib[7]) / float(ours[7]), abs=0.051)
    assert f"{ours[3]} / {ours[4]}" in table and f"{poselib[3]} / {poselib[4]}" in table
    assert table.splitlines()[0].split() == ["device", "CPU", "(--device", "cpu)"]


def test_a_step_past_the_deadline_is_not_started(tmp_path, load_script):
    gc = load_script("gpu_check")
    assert gc.main(["--out", str(tmp_path), "--device", "cpu", "--steps", "fitter", "--total-minutes", "0.5"]) == 0
    assert "n/a (see fitter.log)" in (tmp_path / "gpu_check.txt").read_text()
    assert not (tmp_path / "fitter.log").exists()


@pytest.mark.slow
@pytest.mark.render
def test_every_step_on_cpu(tmp_path, load_script, lmo_dev):
    """All four steps on the CPU (about 10 minutes on 2 cores): each gives its figures, none is n/a."""
    gc = load_script("gpu_check")
    assert gc.main(["--out", str(tmp_path), "--device", "cpu", "--train-minutes", "0.5", "--lmo-minutes", "0.5",
                    "--total-minutes", "30", "--dataset", str(lmo_dev)]) == 0
    table = (tmp_path / "gpu_check.txt").read_text()
    assert "n/a" not in table, table
    for what in ("fitter throughput", "training images/s", "SyntheticScenes 640x480", "LM-O cpu preset"):
        assert what in table
