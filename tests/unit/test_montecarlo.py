"""``flycrane-sitl campaign``'s rows and summary (sitl.testbed.montecarlo), on made-up
reports: what is safe, what met the acceptance, the quantiles and the worst run."""

from __future__ import annotations

import pytest

from sitl.testbed.montecarlo import main, row_of, summarize


def report(rms: float, max_m: float, ori: float, alpha: int = 0, sep: float = 0.8) -> dict:
    return {
        "rms_pos_m": rms,
        "max_pos_m": max_m,
        "rms_ori_deg": ori / 3,
        "max_ori_deg": ori,
        "alpha_violations": alpha,
        "min_separation_m": sep,
        "deadline_miss_ratio": 0.01,
        "completed": True,
        "error": None,
        "perturbation": {"profile": "realistic", "seed": 0},
    }


def test_rows_judge_safety_and_acceptance() -> None:
    good = row_of(0, report(0.02, 0.05, 3.0))
    assert good["safe"] and good["met_acceptance"] and good["perturbation"]["seed"] == 0
    slow = row_of(1, report(0.07, 0.15, 3.0))
    assert slow["safe"] and not slow["met_acceptance"]
    close = row_of(2, report(0.02, 0.05, 3.0, sep=0.45))
    assert not close["safe"] and not close["met_acceptance"]
    bent = row_of(3, report(0.02, 0.05, 3.0, alpha=2))
    assert not bent["safe"]
    crashed = row_of(4, {**report(0.02, 0.05, 3.0), "completed": False})
    assert not crashed["safe"] and not crashed["met_acceptance"]


def test_summary_quantiles_worst_run_and_shares() -> None:
    rows = [row_of(s, report(0.01 * (s + 1), 0.02 * (s + 1), float(s))) for s in range(10)]
    rows.append(row_of(10, report(0.2, 0.5, 20.0, alpha=3, sep=0.3)))
    s = summarize(rows)
    assert s["runs"] == 11
    assert s["rms_pos_m_p50"] == pytest.approx(0.06)
    assert s["rms_pos_m_p95"] == pytest.approx(0.15)  # between 0.10 and 0.20
    assert s["alpha_violations"] == 3 and s["unsafe_runs"] == 1 and s["worst_seed"] == 10
    assert s["met_acceptance"] == pytest.approx(5 / 11)  # RMS <= 5 cm, max <= 10 cm


def test_bad_options_are_refused_naming_them(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["--profile", "gusty"])
    assert exit_.value.code == 2 and "--profile: gusty unknown" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--runs", "0"])
    assert "--runs: must be >= 1" in capsys.readouterr().err
