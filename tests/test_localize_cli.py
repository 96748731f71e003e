"""`localize` as a user meets it: one-line errors instead of tracebacks, names listed, short summaries."""

import numpy as np
import pytest

from localization import cli


def run(argv, capsys) -> tuple[int, str, str]:
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse and our own clear exits
        code = e.code if isinstance(e.code, int) else 2
        out, err = capsys.readouterr()
        return code, out, err + ("" if isinstance(e.code, int) else str(e.code))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("argv", [
    ["evaluate", "--train", "{nope}"],
    ["train", "--train", "{nope}", "--out", "{tmp}/m.pt"],
    ["predict", "--model", "{tmp}/missing.pt", "--runs", "{nope}", "--out", "{tmp}/p.csv"],
    ["evaluate", "--train", "{tmp}", "--models", "knn"],
    ["import", "npy", "--data", "{tmp}/d.npy", "--labels", "{tmp}/l.npy", "--out", "{tmp}/run"],
])
def test_missing_inputs_give_one_line_errors(argv, tmp_path, capsys):
    argv = [a.format(nope=tmp_path / "nope", tmp=tmp_path) for a in argv]
    code, _, err = run(argv, capsys)
    assert code == 2 and "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and ("nope" in lines[0] or "missing.pt" in lines[0] or "run folder" in lines[0]
                                or "d.npy" in lines[0]), lines


def test_unknown_model_names_list_the_known_ones(tmp_path, capsys):
    code, _, err = run(["train", "--model", "sis-mobilnet", "--out", str(tmp_path / "m.pt")], capsys)
    assert code == 2 and "unknown model 'sis-mobilnet'" in err and "sis-mobilenet" in err and "knn" in err
    code, _, err = run(["train", "--model", "knn", "--out", str(tmp_path / "m.pt")], capsys)
    assert code == 2 and "only neural models" in err
    code, _, err = run(["evaluate", "--train", str(tmp_path), "--experiments", "modles"], capsys)
    assert code == 2 and "unknown modles" in err and "small_data" in err


@pytest.mark.parametrize("value", ["1.5", "-0.1", "two"])
def test_memory_unseen_share_out_of_range_is_refused_by_name(value, tmp_path, capsys):
    code, _, err = run(["train", "--memory-unseen-share", value, "--out", str(tmp_path / "m.pt")], capsys)
    lines = [line for line in err.splitlines() if "error:" in line]  # argparse's usage, then one error line
    assert code == 2 and len(lines) == 1 and "--memory-unseen-share" in lines[0] and value in lines[0], err


def test_help_says_what_it_is_once_without_markdown(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    first = "localize: train, evaluate and serve CSI localization models"
    assert text.count("train, evaluate and serve") == 1 and first in text and "`" not in text.split("\n\n")[1]


def test_import_npy_prints_a_short_summary(tmp_path, capsys):
    rng = np.random.default_rng(0)
    pos = np.repeat(rng.integers(0, 4, (60, 1)) * 0.5 + 1.0, 3, axis=1)
    pos[:, 2] = 1.2
    np.save(tmp_path / "d.npy", rng.uniform(0, 30, (60, 3, 51)))
    np.save(tmp_path / "l.npy", np.repeat(pos[:, None, :], 3, axis=1))
    code, out, _ = run(["import", "npy", "--data", str(tmp_path / "d.npy"), "--labels", str(tmp_path / "l.npy"),
                        "--out", str(tmp_path / "run")], capsys)
    assert code == 0 and len(out) < 300 and len(out.splitlines()) == 1, out
    assert "imported 60 samples at 4 points, sensors [1, 2, 3]" in out and "median" in out
