"""The main job's runner: studies in their own processes, logs, failures reported, the results page."""

import re

from experiments.__main__ import main


def test_runner_writes_the_page_and_reports_a_failed_study(tmp_path, capsys):
    out = tmp_path / "results"
    assert main(["--quick", "--only", "momentum_schemes", "--out", str(out), "--jobs", "2"]) == 0
    page = (out / "README.md").read_text()
    assert "## " in page and "failed" not in page.split("## ", 1)[1]
    # every relative link of the page resolves to a file the study wrote
    links = re.findall(r"\]\(([^)\s:#]+)\)", page)
    assert any(link.endswith(".png") for link in links)
    assert all((out / link).exists() for link in links), links
    assert (out / "momentum_schemes" / "log.txt").read_text().strip()

    missing = tmp_path / "no-such-mocap"
    assert main(["--quick", "--only", "momentum_schemes", "--out", str(out), "--data", str(missing)]) == 1
    err = capsys.readouterr().err
    # the failure names the study and shows the end of its log, where the study's own error names the folder
    assert "momentum_schemes failed" in err and str(missing) in err
    assert "This study failed" in (out / "README.md").read_text()


def test_each_job_slot_gets_its_own_cores(monkeypatch):
    from experiments import __main__ as runner

    cores = {0, 1, 2, 3, 5}
    monkeypatch.setattr(runner.os, "sched_getaffinity", lambda pid: cores, raising=False)
    for jobs in (2, 3, 5):
        shares = runner._core_shares(jobs)
        assert len(shares) == jobs and all(shares)
        # disjoint, and together every available core
        assert sum(len(s) for s in shares) == len(cores) and set().union(*shares) == cores
    # one job, or more jobs than cores: no pinning
    assert runner._core_shares(1) == [None]
    assert runner._core_shares(6) == [None] * 6
