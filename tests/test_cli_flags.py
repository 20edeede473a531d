"""Every flag does what it says or is refused (issue 19, item 3): an option that would do nothing
in some combination is an argparse error (exit 2) naming the option it needs; `simulate
--duration` applies to files; one spelling per option; `tiptrack --version`."""

from __future__ import annotations

from importlib import metadata
from pathlib import Path

import pytest

from tiptrack.cli import build_parser, main
from tiptrack.formats import recording


@pytest.fixture(scope="module")
def rec5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first 5 s of nominal, seed 1."""
    path = tmp_path_factory.mktemp("rec") / "nominal-5s.jsonl"
    assert main(["simulate", "nominal", "--duration", "5", "--out", str(path)]) == 0
    return path


def refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run the CLI, assert it exits 2 (argparse's usage error), return what it said."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2, argv
    return capsys.readouterr().err


# (argv, text the message must contain: the option it needs or the one refused). Paths are
# placeholders: each refusal happens before any file is read.
REFUSALS = [
    (["simulate", "nominal", "--truth", "--out", "x.jsonl"], "--truth needs --igtl-serve"),
    (["simulate", "nominal", "--realtime", "--out", "x.jsonl"], "--realtime needs --igtl-serve"),
    (["simulate", "nominal", "--config-out", "c.toml"], "--config-out needs --out"),
    (["simulate", "nominal", "--igtl-serve", "127.0.0.1:0", "--out", "x.jsonl"], "--out"),
    (["simulate", "--list", "--out", "x.jsonl"], "--list"),
    (["simulate", "nominal"], "--out"),
    (["simulate", "nominal", "--duration", "0", "--out", "x.jsonl"], "--duration"),
    (["serve"], "--config, --scenario or --replay"),
    (["serve", "--config", "c.toml", "--truth"], "--truth needs --scenario"),
    (["serve", "--config", "c.toml", "--seed", "3"], "--seed needs --scenario"),
    (["serve", "--scenario", "nominal", "--volume", "ct.nii"], "--volume: only with --web"),
    (["serve", "--replay", "r.bin", "--web", "127.0.0.1:8080"], "--web with --replay"),
    (["serve", "--replay", "r.jsonl", "--scenario", "nominal"], "--replay takes --config"),
    (["serve", "--replay", "r.jsonl", "--connect", "127.0.0.1:1"], "--connect: not with --replay"),
    (["serve", "--replay", "r.jsonl", "--record", "x.ttrec", "--duration", "3"], "--record, --duration: not with --replay"),
    (["serve", "--replay", "r.jsonl", "--rate-hz", "30"], "--rate-hz with --replay needs --config"),
    (["convert", "r.jsonl", "--device", "StylusToOpticalTracker", "--out", "x.jsonl"], "--device needs --out X.igs.mha"),
    (["convert", "r.jsonl", "--clock", "optical", "--out", "x.igs.mha"], "it needs --out FILE.jsonl"),
    (["replay", "r.jsonl", "--out", "fused.csv"], ".jsonl, .npz or .igs.mha"),
    (["evaluate", "fused.npz", "--truth", "r.jsonl"], "FUSED.jsonl"),
]


@pytest.mark.parametrize(("argv", "needed"), REFUSALS, ids=[" ".join(a) for a, _ in REFUSALS])
def test_an_option_that_would_do_nothing_is_refused_naming_what_it_needs(
        argv: list[str], needed: str, capsys: pytest.CaptureFixture[str]) -> None:
    err = refused(argv, capsys)
    assert needed in err, err


def test_frame_hz_on_a_file_that_is_not_an_ndi_export_is_refused(rec5: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    err = refused(["convert", str(rec5), "--frame-hz", "60", "--out", str(tmp_path / "x.jsonl")], capsys)
    assert "--frame-hz applies to NDI Track exports only" in err and "--format ndi" in err, err
    assert not (tmp_path / "x.jsonl").exists()


def test_duration_applies_to_the_file_and_is_the_beginning_of_the_same_session(rec5: Path, tmp_path: Path) -> None:
    full_path = tmp_path / "full.jsonl"
    assert main(["simulate", "nominal", "--out", str(full_path)]) == 0
    cut, full = recording.read(rec5), recording.read(full_path)
    assert cut.header.scenario["duration_s"] == 5.0 and full.header.scenario["duration_s"] == 60.0
    assert max(s.t_arrival_ns for s in cut.samples) <= 5_000_000_000
    assert cut.truth[-1]["t_ns"] == 5_000_000_000
    # Seed for seed the same messages as the whole run's, up to 5 s.
    assert cut.samples == [s for s in full.samples if s.t_arrival_ns <= 5_000_000_000]
    assert cut.truth == [t for t in full.truth if t["t_ns"] <= 5_000_000_000]


def test_a_duration_longer_than_the_scenario_is_refused_before_writing(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "long.jsonl"
    assert main(["simulate", "nominal", "--duration", "100", "--out", str(out)]) == 2
    assert "--duration 100 s is longer than nominal (60 s)" in capsys.readouterr().err
    assert not out.exists()


def test_one_spelling_per_option() -> None:
    p = build_parser()
    sub = next(a for a in p._actions if a.dest == "command").choices  # type: ignore[union-attr]
    serve_help = sub["serve"].format_help()
    # Output rate: --rate-hz (replay, dropout-test, serve); method: --method (replay, serve).
    assert "--rate-hz" in sub["replay"].format_help() and "--rate-hz" in serve_help
    assert "--method" in serve_help and "--pipeline" not in serve_help
    # The old serve spelling still parses (tests/test_service_cli.py and scripts use it), hidden.
    assert p.parse_args(["serve", "--replay", "r.ttrec", "--pipeline", "interim"]).pipeline == "interim"
    assert p.parse_args(["serve", "--replay", "r.ttrec", "--method", "fused"]).pipeline == "fused"


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"tiptrack {metadata.version('tiptrack')}"
