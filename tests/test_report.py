"""The sweep report (rnnctl.experiments.report) keys its groups on every setting that varies
across jobs, not on a fixed list: different controllers are never pooled as if they were seeds."""
import csv

from rnnctl.experiments import report
from rnnctl.experiments.app import run

QUICK = ("sim.steps=60", "sweep.seeds=2", "experiment.plots=false", "sim.progress=false")


def jobs(compose_cfg, tmp_path, settings):
    for i, ov in enumerate(settings):
        run(compose_cfg(*ov, *QUICK), tmp_path / str(i))
        (tmp_path / str(i) / ".hydra").mkdir(exist_ok=True)
        (tmp_path / str(i) / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in ov))


def test_a_setting_varied_across_jobs_is_an_axis_of_the_groups(compose_cfg, tmp_path, capsys):
    jobs(compose_cfg, tmp_path, [["controller.omega_n=10"], ["controller.omega_n=40"]])
    assert report.main([str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "the jobs differ in controller.omega_n" in text
    with open(tmp_path / "report_groups.csv") as f:
        groups = list(csv.DictReader(f))
    pd = [g for g in groups if g["controller"] == "pd"]
    assert sorted(g["controller.omega_n"] for g in pd) == ["10.0", "40.0"] and all(g["n"] == "1" for g in pd)
    assert len(groups) == 4  # (pd, pd_rnn) x (10, 40): nothing pooled
    with open(tmp_path / "report.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["controller.omega_n"] for r in rows} == {"10.0", "40.0"}
    assert "pd omega_n=10.0: n=1" in text and "pd omega_n=40.0: n=1" in text


def test_jobs_that_differ_only_by_seed_pool_into_one_group(compose_cfg, tmp_path):
    jobs(compose_cfg, tmp_path, [["seed=0"], ["seed=10"]])
    raw, axes = report.load(tmp_path)
    assert axes == []
    from rnnctl.sim.metrics import group_summary

    groups = group_summary([r for _, _, r in raw])
    assert [(g["controller"], g["n"]) for g in groups] == [("pd", 2), ("pd_rnn", 4)]


def test_jobs_that_differ_in_beta_print_it_once_and_pool_pd(compose_cfg, tmp_path, capsys):
    jobs(compose_cfg, tmp_path, [["rnn.beta=0.5"], ["rnn.beta=0.8"]])
    assert report.main([str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "the jobs differ in rnn.beta" in text
    assert "  pd: n=2," in text and "  pd_rnn beta=0.5: n=2," in text and "  pd_rnn beta=0.8: n=2," in text
    assert "None" not in text
