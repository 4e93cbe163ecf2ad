"""A new user's bad input to a `semmap` command: a clear error naming the flag (or field, or file)
and the value, exit status 2, before any long work starts and with nothing written."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from services.cli import main


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, err


@pytest.mark.parametrize("command", ["process", "demo"])
@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--analyzers", "0"], r"analyzers \(--analyzers\) must be a whole number >= 1, got 0"),
        (["--analyzers", "-3"], r"analyzers \(--analyzers\) must be a whole number >= 1, got -3"),
        (["--clock-offset", "nan"], r"clock_offset_s \(--clock-offset\) must be a finite number of seconds, got nan"),
        (["--clock-offset", "inf"], r"clock_offset_s \(--clock-offset\) must be a finite number of seconds, got inf"),
        (["--heatmap-cache", "{file}"], r"heatmap_cache \(--heatmap-cache\) '{file}': {file} is a file, not a folder"),
    ],
)
def test_process_refuses_bad_options_before_any_service_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, flags: list[str], says: str
) -> None:
    """`--analyzers 0` started every service but an analyzer and left the replay waiting for one
    (a hang); `--clock-offset nan` started them all, the analyzer refused it, and the run ended in
    asyncio's "Task exception was never retrieved" traceback."""
    out = tmp_path / "out"
    (tmp_path / "f.txt").write_text("a file")
    fill = {"file": str(tmp_path / "f.txt")}
    bundle = [str(tmp_path / "bundle")] if command == "process" else []  # refused before it is read
    code, err = _run([command, *bundle, "--out", str(out), *(f.format(**fill) for f in flags)], capsys)
    assert code == 2
    assert err.startswith(f"semmap {command}: error: "), err
    assert re.search(says.format(**fill), err), err
    assert not out.exists()


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--frames", "-1"], "frames must be a whole number >= 0, got -1"),  # wrote a bundle of -1 frames
        (["--height", "100000000"], "height must be a whole number of pixels within 1-8192, got 100000000"),
        (["--width", "0"], "width must be a whole number of pixels within 1-8192, got 0"),
        (["--fps", "0"], "fps must be a positive number, got 0.0"),  # ZeroDivisionError
        (["--fps", "inf"], "fps must be a positive number, got inf"),  # a hang
        (["--fps", "nan"], "fps must be a positive number, got nan"),  # "arange: cannot compute length"
        (["--speed", "-3"], "speed must be a positive number, got -3.0"),
        (["--gps-noise", "nan"], r"gps_sigma_h \(--gps-noise\) must be a number >= 0, got nan"),
        (["--gps-noise", "-1"], r"gps_sigma_h \(--gps-noise\) must be a number >= 0, got -1.0"),
        (["--angle-noise", "inf"], r"angle_sigma \(--angle-noise\) must be a number >= 0, got inf"),  # NaN yaw
        (["--clock-offset", "nan"], r"clock_offset_s \(--clock-offset\) must be .* within \+-86400, got nan"),
        (["--clock-offset", "1e300"], r"clock_offset_s \(--clock-offset\) must be .*, got 1e\+300"),
        (["--drone", "a/b"], r"drone must match \[A-Za-z0-9_-\]\+ .*, got 'a/b'"),  # a bundle no replay takes
        (["--seed", "-1"], "seed must be a whole number >= 0, got -1"),  # "expected non-negative integer"
    ],
)
def test_simulate_refuses_what_it_cannot_fly_or_render_before_writing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str], says: str
) -> None:
    """Each of these was a traceback, a hang, numpy's words without the flag, or exit 0 with a
    bundle of NaN telemetry, garbage stamps or an id the bus cannot carry."""
    out = tmp_path / "out"
    code, err = _run(["simulate", "--out", str(out), "--frames", "2", "--width", "96", "--height", "54", *flags],
                     capsys)  # fmt: skip
    assert code == 2
    assert err.startswith("semmap simulate: error: ") and re.search(says, err), err
    assert not out.exists()


SMALL = ["--frames", "2", "--width", "96", "--height", "54"]


@pytest.fixture(scope="module")
def old_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated bundle of three frames in ``frames/`` (another seed than the new ones below)."""
    from common.sim.bundle import simulate

    out = tmp_path_factory.mktemp("old") / "bundle"
    simulate(out, frames=3, width=96, height=54, seed=1, frames_dir=True, progress=False)
    return out


def _contents(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("held", ["a bundle", "files"])
def test_simulate_refuses_an_out_that_is_not_empty_without_force(
    old_bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], held: str
) -> None:
    """It wrote the new bundle over the old one without a word, the old files beside the new ones."""
    out = tmp_path / "out"
    if held == "a bundle":
        shutil.copytree(old_bundle, out)
    else:
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    before = _contents(out)
    code, err = _run(["simulate", "--out", str(out), *SMALL], capsys)
    assert code == 2
    says = f"semmap simulate: error: out (--out) '{out}' is not empty (it holds {held}): give a new folder, or " \
           "--force to replace it\n"  # fmt: skip
    assert err == says, err  # one line: refused before the scene was built or a frame rendered
    assert _contents(out) == before


@pytest.mark.parametrize("frames_dir", [False, True], ids=["video", "frames"])
def test_simulate_force_replaces_the_bundle_in_out_leaving_none_of_its_files(
    old_bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], frames_dir: bool
) -> None:
    """Over a bundle of three frames in ``frames/``: a new one of two frames left the old third frame
    there (the replay sent all three) and a new ``video.mp4`` left the old ``frames/`` beside it.
    A file that is no bundle's stays."""
    from common.bundle import load_bundle, read_frames

    out = tmp_path / "out"
    shutil.copytree(old_bundle, out)
    (out / "notes.txt").write_text("mine")
    code, err = _run(["simulate", "--out", str(out), "--force", *SMALL, *(["--frames-dir"] if frames_dir else [])],
                     capsys)  # fmt: skip
    assert code == 0, err
    video = "frames" if frames_dir else "video.mp4"
    want = {"bundle.json", video, "telemetry.csv", "video.SRT", "terrain.npz", "terrain.bt", "truth.geojson",
            "overview.png", "notes.txt"}  # fmt: skip
    assert {p.name for p in out.iterdir()} == want
    if frames_dir:
        assert sorted(p.name for p in (out / "frames").iterdir()) == ["000000.jpg", "000001.jpg"]
    bundle = load_bundle(out)
    assert bundle.meta["scene"]["seed"] == 0 and bundle.frames == 2
    assert len(list(read_frames(bundle))) == 2
    assert (out / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--synthetic", "0"], "--synthetic must be a whole number of patches >= 1, got 0"),  # numpy's words
        (["--synthetic", "-3"], "--synthetic must be a whole number of patches >= 1, got -3"),
        (["--batch-size", "0"], "batch_size must be a whole number >= 1, got 0"),  # ZeroDivisionError
        (["--batch-size", "-1"], "batch_size must be a whole number >= 1, got -1"),  # trained, exit 0
        (["--epochs", "0"], "epochs must be a whole number >= 1, got 0"),  # untrained weights, exit 0
        (["--max-steps", "-1"], "max_steps must be a whole number >= 0, got -1"),  # no step, exit 0
        (["--patience", "-1"], "patience must be a whole number >= 0, got -1"),
        (["--threads", "-2"], "threads must be a whole number >= 0, got -2"),
        (["--lr", "nan"], "lr must be a positive number, got nan"),  # said after the patches were made
        (["--mine-min-p", "nan"], r"--mine-min-p must be a probability within \[0, 1\), got nan"),
        # said as `semmap bench ablation --layers` says it (was "layers must be among ..., got ['bogus']")
        (["--layers", "bogus"], "--layers must be comma-separated layers among conv1,.*, got 'bogus'"),
    ],
)
def test_train_refuses_a_bad_setting_before_making_any_data(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flags: list[str], says: str
) -> None:
    argv = ["train", "--synthetic", "40", "--epochs", "1", "--max-steps", "1", "--out", str(tmp_path / "w.pt")]
    code, err = _run([*argv, *flags], capsys)
    assert code == 2
    assert err.startswith("semmap train: error: ") and re.search(says, err), err
    assert err.count("\n") == 1, err  # refused before the data was made (no progress bar)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--synthetic", "0"], "--synthetic must be a whole number of patches >= 1, got 0"),
        (["--synthetic", "20", "--threshold", "2"], r"--threshold must be a probability within \(0, 1\), got 2.0"),
        (["--synthetic", "20", "--threshold", "nan"], r"--threshold must be a probability within \(0, 1\), got nan"),
        (["--synthetic", "20", "--threads", "-4"], r"--threads must be >= 0 \(0: torch's default\), got -4"),
    ],
)
def test_model_eval_refuses_a_bad_setting(capsys: pytest.CaptureFixture[str], flags: list[str], says: str) -> None:
    """--threshold 2 and nan printed figures (accuracy 0.6, precision nan) with exit 0."""
    code, err = _run(["model", "eval", *flags], capsys)
    assert code == 2
    assert err.startswith("semmap model eval: error: ") and re.search(says, err), err


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["raycast", "--rays", "0"], "argument --rays: must be a whole number >= 1, got '0'"),  # ZeroDivisionError
        (["raycast", "--rays", "-5"], "argument --rays: must be a whole number >= 1, got '-5'"),  # numpy's words
        (["raycast", "--rays", "10", "--octomap-rays", "20"], r"--octomap-rays \(20\) must be at most --rays \(10\)"),
        (["ablation", "--lambdas", "abc"], "--lambdas must be comma-separated numbers >= 0 .*, got 'abc'"),
        (["ablation", "--layers", "bogus"], "--layers must be comma-separated layers among conv1,.*, got 'bogus'"),
        # these started minutes of work with the bad value
        (["pipeline", "--frames", "0"], "argument --frames: must be a whole number >= 1, got '0'"),
        (["pipeline", "--window", "0"], "argument --window: must be a whole number >= 1, got '0'"),
        (["overload", "--minutes", "-1"], "argument --minutes: must be a positive number, got '-1'"),
        (["overload", "--factor", "0"], "argument --factor: must be a positive number, got '0'"),
        (["train", "--patches", "0"], "argument --patches: must be a whole number >= 1, got '0'"),
        (["train", "--steps", "-1"], "argument --steps: must be a whole number >= 1, got '-1'"),
    ],
)
def test_bench_refuses_a_bad_size_naming_the_flag(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = main(["bench", *argv])
    except SystemExit as exit_:  # argparse's own refusal
        code = int(exit_.code or 0)
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert re.search(f"semmap bench: error: {says}", err), err


@pytest.mark.parametrize(
    ("text", "layers"),
    [(",", ()), ("", ()), ("conv5, conv6", ("conv5", "conv6")), ("conv1,", ("conv1",)), ("bogus", None),
     ("conv1,conv1", None), ("conv1,conv7", None)],
)  # fmt: skip
def test_train_and_bench_ablation_read_their_layers_alike(text: str, layers: tuple[str, ...] | None) -> None:
    """`semmap train --layers ,` trains with the class-mean loss on no layer; `semmap bench ablation
    --layers ,` was refused, and so was `conv5, conv6` (the space). One parser reads both flags; a
    layer named twice (its loss counted twice in training) is refused by both. Parsed, never run."""
    from common.model.layers import CONV_LAYERS
    from services.cli import _bench_lists, build_parser
    from services.model_cli import train_config

    parser = build_parser()
    train = parser.parse_args(["train", "--synthetic", "40", "--out", "w.pt", "--layers", text])
    bench = parser.parse_args(["bench", "ablation", "--layers", text])
    if layers is not None:
        assert train_config(train).layers == layers
        assert _bench_lists(bench)[1] == layers
        return
    says = f"--layers must be comma-separated layers among {','.join(CONV_LAYERS)}, each once (none: ','), got {text!r}"
    for read in (lambda: train_config(train), lambda: _bench_lists(bench)):
        with pytest.raises(ValueError, match=re.escape(says)):
            read()


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        # each failed only once the service was up: the mkdir said "[Errno 17] File exists", the
        # report and the stats at the end of the flight or at the exit
        (["mapper", "--out", "{file}"], "mapper.out '{file}': {file} is a file, not a folder"),
        (["groundstation", "--out", "{file}/sub"], "groundstation.out '{file}/sub': {file} is a file, not a folder"),
        (["replay", "--bundle", "{tmp}", "--report", "{tmp}"], "replay.report '{tmp}': {tmp} is a folder"),
        (["replay", "--bundle", "{tmp}", "--report", "{tmp}/no/r.json"],
         "replay.report '{tmp}/no/r.json': the folder {tmp}/no does not exist"),
        (["router", "--stats-file", "{tmp}"], "--stats-file '{tmp}': {tmp} is a folder"),
        # the analyzer started and failed each write, frame after frame
        (["analyzer", "--overlay-dir", "{file}"], "analyzer.overlay_dir '{file}': {file} is a file, not a folder"),
        (["analyzer", "--heatmap-cache", "{file}/m"],
         "analyzer.heatmap_cache '{file}/m': {file} is a file, not a folder"),
        # a token no service declares: the lossless replay waited for it for ever
        (["replay", "--bundle", "{tmp}", "--wait-for", "mapper", "--wait-for", "maper"],
         "replay.wait_for names no service: maper (services: analyzer, projector, mapper,"),
    ],
)  # fmt: skip
def test_run_refuses_an_output_it_cannot_write_and_a_wait_for_no_service_at_the_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], says: str
) -> None:
    (tmp_path / "f.txt").write_text("a file")
    fill = {"tmp": str(tmp_path), "file": str(tmp_path / "f.txt")}
    # no router answers there: a command the settings let through would fail to open its session
    bus = ["--mode", "client", "--connect", "tcp/127.0.0.1:1"]
    code, err = _run(["run", *(a.format(**fill) for a in argv), *bus], capsys)
    assert code == 2
    assert f"error: {says.format(**fill)}" in err and "Zenoh session" not in err, err


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["process", "{tmp}", "--out", "{file}"], "--out '{file}': {file} is a file, not a folder"),
        (["simulate", "--out", "{file}/b", "--frames", "2"],
         r"out \(--out\) '{file}/b': {file} is a file, not a folder"),
        (["bundle", "make", "--video", "{file}", "--telemetry", "{file}", "--out", "{file}"],
         "--out '{file}': {file} is a file, not a folder"),
        (["model", "export", "--weights", "{tmp}", "--onnx", "{tmp}/x.onnx"],
         "weights file {tmp} is a folder, not a weights file"),  # "not found (train one with ...)"
        (["model", "eval", "--real", "{file}"], "real image folder {file} is a file, not a folder"),  # "not found"
    ],
)  # fmt: skip
def test_a_file_where_a_folder_is_wanted_and_the_reverse_are_said_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], says: str
) -> None:
    """`--out` onto a file said "[Errno 17] File exists: '...'" (bundle make after the terrain was
    built); a folder given as the weights, a file as the real photos' folder, were "not found"."""
    (tmp_path / "f.txt").write_text("a file")
    fill = {"tmp": str(tmp_path), "file": str(tmp_path / "f.txt")}
    code, err = _run([a.format(**fill) for a in argv], capsys)
    assert code == 2
    assert re.search(f"error: {says.format(**fill)}", err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]


WEIGHTS = Path(__file__).resolve().parents[2] / "common" / "model" / "weights" / "dronenet_synth.pt"


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        # refused by the calibration only after the 3000 negatives were made
        (["calibrate", str(WEIGHTS), "--fpr", "2", "--out", "{tmp}/c.pt"],
         r"--fpr must be a share of the negatives within \(0, 1\), got 2.0"),
        (["calibrate", str(WEIGHTS), "--fpr", "nan", "--out", "{tmp}/c.pt"],
         r"--fpr must be a share of the negatives within \(0, 1\), got nan"),
        (["sheet", "--out", "{tmp}/s.png", "--rows", "0"], "--rows must be within 1-100, got 0"),  # an empty sheet
        (["sheet", "--out", "{tmp}/s.png", "--cols", "-1"], "--cols must be within 1-100, got -1"),
        # OpenCV's "could not find a writer for the specified extension" traceback, after the work
        (["sheet", "--out", "{tmp}/s.txt"], r"--out '{tmp}/s.txt': no image format has its suffix \(a .png, say\)"),
        (["sheet", "--out", "{tmp}"], "--out '{tmp}': {tmp} is a folder"),
        (["import-caffe", "--prototxt", "{png}", "--caffemodel", "{png}", "--out", "{tmp}/c.pt"],
         "{png}: not a prototxt \\(text\\) file: 'utf-8' codec"),  # without the file
    ],
)  # fmt: skip
def test_model_commands_refuse_a_bad_option_before_the_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], says: str
) -> None:
    (tmp_path / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    fill = {"tmp": str(tmp_path), "png": str(tmp_path / "a.png")}
    code, err = _run(["model", *(a.format(**fill) for a in argv)], capsys)
    assert code == 2
    assert re.search(f"semmap model {argv[0]}: error: {says.format(**fill)}", err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]
