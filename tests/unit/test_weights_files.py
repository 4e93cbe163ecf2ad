"""Every command that loads weights by path says a file that is not semmap weights in one line, from
one place (``load_weights``), instead of torch's paragraph ("Weights only load failed ... Unsupported
operand 91")."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from common.model.detector import DEFAULT_WEIGHTS, load_weights
from common.model.errors import ModelError
from services.cli import main

GOOD = str(DEFAULT_WEIGHTS)


@pytest.fixture
def bad(tmp_path: Path) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text('[bus]\nroot = "fleet"\n')  # a settings file given where weights go
    return path


@pytest.mark.parametrize(
    "argv",
    [
        ["model", "average", GOOD, "{bad}", "--out", "{tmp}/avg.pt"],
        ["model", "average", "{bad}", GOOD, "--out", "{tmp}/avg.pt"],
        ["model", "calibrate", "{bad}", "--fpr", "0.05", "--negatives", "100", "--out", "{tmp}/cal.pt"],
        ["model", "calibrate", GOOD, "--match", "{bad}", "--negatives", "100", "--out", "{tmp}/cal.pt"],
        ["model", "export", "--weights", "{bad}", "--onnx", "{tmp}/x.onnx"],
        ["model", "eval", "--weights", "{bad}", "--synthetic", "8"],
        ["train", "--synthetic", "8", "--init", "{bad}", "--max-steps", "1", "--out", "{tmp}/t.pt"],
        # said before the data is made (here a folder that is not there, which would be said first)
        ["train", "--data", "{tmp}/no_such_folder", "--init", "{bad}", "--out", "{tmp}/t.pt"],
    ],
)
def test_a_file_that_is_no_weights_is_one_line_naming_it(
    argv: list[str], bad: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([a.format(bad=bad, tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.endswith(f": could not read weights file {bad} (not a semmap/torch weights file)\n"), err
    assert err.count("\n") == 1 and "Unsupported operand" not in err
    assert not list(tmp_path.glob("*.pt")) and not list(tmp_path.glob("*.onnx"))  # nothing written


def test_torch_files_that_are_not_semmap_weights_are_said_in_one_line(tmp_path: Path) -> None:
    torch.save(torch.zeros(3), tmp_path / "tensor.pt")
    torch.save({"format": "other", "state_dict": {}}, tmp_path / "other.pt")
    torch.save({"format": "semmap-dronenet", "state_dict": {"x": torch.zeros(2)}}, tmp_path / "unfit.pt")
    torch.save({"format": "semmap-dronenet", "state_dict": {}, "mean_bgr": 104.0}, tmp_path / "mean.pt")
    cases = {
        "tensor.pt": r"tensor.pt \(a torch file, but not semmap's: a Tensor, not a 'semmap-dronenet' dict\)",
        "other.pt": r"other.pt \(a torch file, but not semmap's: format 'other'",
        "unfit.pt": r"unfit.pt: weights do not fit DroneNet: Missing key\(s\) in state_dict: \"conv1.weight\"",
        "mean.pt": r"mean.pt: a semmap weights file without a state_dict or a 3-value mean_bgr \(got mean_bgr 104.0\)",
    }
    for name, match in cases.items():
        with pytest.raises(ModelError, match=match) as got:
            load_weights(tmp_path / name)
        assert "\n" not in str(got.value) and len(str(got.value)) < 320
    (tmp_path / "back.pt").write_bytes((Path(GOOD)).read_bytes())
    assert load_weights(tmp_path / "back.pt")[1] == load_weights(GOOD)[1]
