"""Small bad inputs end in one line each (issue 23, item 6): negative limits and thread counts,
a zero shard size, a negative difficulty threshold, and Ctrl-C (exit 130, how to resume)."""

from __future__ import annotations

import pytest

from trajbench import cli
from trajbench.cli import main
from trajbench.datasets.synthetic import generate


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("small-inputs") / "data"
    generate("av1", root, 2, seed=1, split="val", progress=False)
    return root


def _eval(data, tmp_path, *extra):
    return main(["eval", "--predictor", "constant_velocity", "--dataset", "synthetic", "--root",
                 str(data), "--out", str(tmp_path / "out"), "--device", "cpu", "--no-progress",
                 *extra])


@pytest.mark.parametrize(("extra", "message"), [
    (("--limit", "-1"), "error: --limit -1: must be an integer >= 1"),
    (("--threads", "-1"), "error: --threads -1: must be an integer >= 1"),
    (("--batch-size", "0"), "error: --batch-size 0: must be an integer >= 1"),
])
def test_eval_counts(data, tmp_path, capsys, extra, message):
    assert _eval(data, tmp_path, *extra) == 2
    err = capsys.readouterr().err
    assert err == message + "\n"
    assert not (tmp_path / "out").exists()


def test_preprocess_shard_size_zero(data, tmp_path, capsys):
    code = main(["preprocess", "--dataset", "synthetic", "--root", str(data), "--split", "val",
                 "--out", str(tmp_path / "cache"), "--shard-size", "0", "--no-progress"])
    assert code == 2
    assert capsys.readouterr().err == "error: --shard-size 0: must be an integer >= 1\n"


def test_train_refuses_a_negative_tau_and_limits(data, tmp_path, capsys):
    base = ["train", "--predictor", "dgfnet", "--dataset", "synthetic", "--root", str(data),
            "--seed", "0", "--out", str(tmp_path / "run"), "--epochs", "1", "--no-progress"]
    assert main([*base, "--set", "tau=-5"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "tau must be a positive distance" in err
    assert err.count("\n") == 1, err
    assert main([*base, "--limit-val", "-1"]) == 2
    assert capsys.readouterr().err == "error: --limit-val -1: must be an integer >= 1\n"


def test_ctrl_c_is_one_line_and_exit_130(monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    args = parser.parse_args(["list"])
    monkeypatch.setattr(parser, "parse_args", lambda argv=None: args)
    monkeypatch.setattr(args, "func", interrupted)
    assert main(["list"]) == 130
    assert capsys.readouterr().err == "\ninterrupted; rerun the same command to resume\n"
