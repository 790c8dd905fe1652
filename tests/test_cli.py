"""The `palletjax evaluate` console script on a tiny configuration."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from palletjax import cli

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# 10 boxes (2 of each paper size) on a 12 x 12 x 12 pallet: the 10x8x6 still fits.
TINY_ARGS = ["--episodes", "2", "--batch", "2", "--box-counts", "2", "2", "2", "2", "2", "--pallet", "12", "12", "12"]


def test_evaluate_writes_a_report_and_a_picture(tmp_path, capsys):
    report_path, picture_path = tmp_path / "out" / "report.json", tmp_path / "pallet.png"
    code = cli.main(["evaluate", *TINY_ARGS, "--planner", "dbl", "--seed", "3",
                     "--json", str(report_path), "--render", str(picture_path)])  # fmt: skip
    assert code == 0
    report = json.loads(report_path.read_text())
    per_episode = report["per_episode"]
    assert len(per_episode["utilisation"]) == 2 and len(per_episode["boxes_placed"]) == 2
    for name in ("utilisation", "boxes_placed"):
        values = np.asarray(per_episode[name], float)
        stats = report[name]
        assert set(stats) == {"mean", "std", "min", "max"}
        assert stats["mean"] == pytest.approx(values.mean())
        assert stats["std"] == pytest.approx(values.std())
        assert stats["min"] == pytest.approx(values.min()) and stats["max"] == pytest.approx(values.max())
    assert all(1 <= n <= 10 for n in per_episode["boxes_placed"])
    assert all(0.0 < u <= 1.0 for u in per_episode["utilisation"])
    # Utilisation is a whole number of cubic inches over 12^3.
    for u in per_episode["utilisation"]:
        assert u * 12**3 == pytest.approx(round(u * 12**3), abs=1e-3)
    assert report["planner"] == "dbl" and report["episodes"] == 2 and report["seed"] == 3
    assert report["config"]["box_counts"] == [2, 2, 2, 2, 2]
    assert report["config"]["pallet_length"] == 12
    assert report["batch"] == 2 and report["params"] == {"box_mass_min": 1.0, "box_mass_max": 10.0}
    assert picture_path.read_bytes()[:8] == PNG_SIGNATURE
    assert picture_path.stat().st_size > 1000
    umask = os.umask(0)
    os.umask(umask)
    assert picture_path.stat().st_mode & 0o777 == 0o666 & ~umask  # a new file's usual mode, not mkstemp's 0600
    output = capsys.readouterr().out
    assert "utilisation" in output and str(report_path) in output


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--buffer", "7"], "buffer_size must be in 1..5"),
        (["--buffer", "0"], "buffer_size"),
        (["--box-counts", "2", "2"], "box_counts has 2 entries but box_sizes has 5"),
        (["--pallet", "5", "5", "5"], "box_sizes[0]=(10, 8, 6) fits the 5x5x5 pallet in no orientation"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--seed", str(2**32)], "--seed must be in 0..4294967295"),  # jax would read it as seed 0
        (["collect", "--out", "unused", "--iteration", str(2**31)], "--iteration must be in 0..2147483647"),
        (["collect", "--out", "unused", "--seed", "-1"], "--seed must be in 0..4294967295"),
        (["relabel", "--data", "a", "--out", "b", "--seed", str(2**32)], "--seed must be in 0..4294967295"),
        (["relabel", "--data", "a", "--out", "b", "--engine", "c", "--workers", "0"], "--workers must be in 1..1024"),
        (["relabel", "--data", "a", "--out", "b", "--workers", "2"], "--workers is for --engine c"),
        (["relabel", "--data", "a", "--out", "b", "--engine", "c", "--devices", "1"], "--devices is for --engine mjx"),
        (["collect", "--out", "unused", "--workers", "2"], "--workers is for --engine c"),
        (["collect", "--out", "unused", "--devices", "0"], "--devices must be in 1.."),
        (["collect", "--out", "unused", "--num-processes", "2", "--process-id", "0"], "only with --distributed"),
        (["collect", "--out", "unused", "--distributed", "--num-processes", "2"], "--num-processes and --process-id go together"),
        (["collect", "--out", "unused", "--distributed", "--num-processes", "2", "--process-id", "2"],
         "--process-id must be in 0..1, got 2"),
        (["collect", "--out", "unused", "--distributed", "--num-processes", "0", "--process-id", "0"],
         "--num-processes must be >= 1, got 0"),
        (["relabel", "--data", "a", "--out", "b", "--devices", "999"], "--devices must be in 1.."),
        (["train-mask", "--data", "a", "--out", "b", "--seed", str(2**40)], "--seed must be in 0..4294967295"),
    ],
)
def test_bad_arguments_exit_with_code_2_and_name_the_field(argv, field, capsys):
    command = argv[0] if argv[0] in ("collect", "relabel", "train-mask") else "evaluate"
    assert cli.main(argv if command != "evaluate" else ["evaluate", *argv]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"palletjax {command}: error:")
    assert field in error
    assert not os.path.exists("unused")  # refused before anything is written


def test_output_paths_and_training_flags_are_checked_before_any_work(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("not a folder")
    made = [tmp_path / name for name in ("data", "out", "run")]  # none may appear
    cases = [
        (["evaluate", "--json", str(tmp_path)], "--json", "is a folder: name a file"),
        (["evaluate", "--render", str(a_file / "pallet.png")], "--render", "is not a writable folder"),
        (["collect", "--out", str(a_file)], "--out", "exists and is not a folder"),
        (["collect", "--out", str(made[0]), "--json", str(tmp_path)], "--json", "is a folder"),
        (["collect", "--out", str(made[0]), "--distributed", "--devices", "1"], "--devices", "not with --distributed"),
        (["relabel", "--data", str(tmp_path / "missing"), "--out", str(made[1])], "--data", "is not a folder"),
        (["relabel", "--data", str(tmp_path), "--out", str(a_file)], "--out", "exists and is not a folder"),
        (["train-mask", "--data", str(tmp_path), "--out", str(a_file)], "--out", "exists and is not a folder"),
        (["train-mask", "--data", str(tmp_path), "--out", str(made[2]), "--lr", "inf"], "--lr", "must be finite"),
        (["train-mask", "--data", str(tmp_path), "--out", str(made[2]), "--positive-weight", "nan"],
         "--positive-weight", "must be finite"),
        # the network's flags before the data is read: --data here holds no samples, which would be said first
        (["train-mask", "--data", str(tmp_path), "--out", str(made[2]), "--features", "0"], "--features",
         "features must be positive integers"),
    ]
    for argv, flag, message in cases:
        assert cli.main(argv) == 2, argv
        error = capsys.readouterr().err
        assert error.startswith(f"palletjax {argv[0]}: error: {flag}") and message in error, (argv, error)
    assert not any(path.exists() for path in made)


def test_unknown_planner_is_an_argparse_error(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["evaluate", "--planner", "greedy"])
    assert exit_info.value.code == 2
    assert "greedy" in capsys.readouterr().err
