"""benchmarks/vs_anchor.py's summary of earlier runs (--from-json): several files' rounds are
counted apart and the medians taken over all of them. No anchor and no timing runs here."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "vs_anchor.py"


@pytest.fixture(scope="module")
def vs_anchor():
    spec = importlib.util.spec_from_file_location("vs_anchor_under_test", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run_file(path: Path, anchor: float, replay_2: float, rounds: int = 1) -> Path:
    """A --json run's file as vs_anchor writes it: a comment, the measurements, a summary line."""
    lines = ["# x86_64, 2 cores; a comment line"]
    for rnd in range(rounds):
        common = {"dtype": "float64", "batch": 16, "steps": 1000, "round": rnd}
        lines.append(json.dumps({"what": "anchor", "rollout_steps_per_s": anchor + rnd, **common}))
        lines.append(json.dumps({"what": "closed_loop", "rnnctl_threads": 1, "rollout_steps_per_s": 10.0, **common}))
        lines.append(json.dumps({"what": "closed_loop_scan", "rnnctl_threads": 2, "scan_replay": True,
                                 "rollout_steps_per_s": replay_2 + rnd, "compile_s": 1.0, **common}))
    lines.append(json.dumps({"summary": {"dtype": "float64", "batch": 16, "rounds": rounds}}))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_two_files_are_two_rounds_and_the_medians_span_both(vs_anchor, tmp_path):
    a = _run_file(tmp_path / "a.jsonl", anchor=100.0, replay_2=300.0)
    b = _run_file(tmp_path / "b.jsonl", anchor=200.0, replay_2=500.0)
    records = vs_anchor.read_runs([a, b])
    assert sorted({r["round"] for r in records}) == [0, 1]  # (both files numbered their round 0)
    (row,) = vs_anchor.summarize(records)
    assert row["rounds"] == 2
    assert row["anchor"] == 150.0 and row["replay_2"] == 400.0  # medians over the two files
    assert row["ratio_now"] == pytest.approx(400.0 / 150.0)


def test_a_later_file_follows_an_earlier_file_of_several_rounds(vs_anchor, tmp_path):
    a = _run_file(tmp_path / "a.jsonl", anchor=100.0, replay_2=300.0, rounds=3)
    b = _run_file(tmp_path / "b.jsonl", anchor=200.0, replay_2=500.0, rounds=2)
    records = vs_anchor.read_runs([a, b])
    assert sorted({r["round"] for r in records}) == [0, 1, 2, 3, 4]
    assert vs_anchor.summarize(records)[0]["rounds"] == 5
    assert all("summary" not in r for r in records)


def test_a_missing_file_is_named_before_anything_runs(vs_anchor, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        vs_anchor.main(["--from-json", str(tmp_path / "nowhere.jsonl")])
    assert exc.value.code == 2 and "no such file" in capsys.readouterr().err
