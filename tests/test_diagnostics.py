"""Relabelling (ESPER, expected return), the luck analysis, and the diagnose report."""

import json

import numpy as np
import pytest

from seqrl.config import DiagnoseConfig
from seqrl.data.episodes import Episodes
from seqrl.diagnostics.relabel import EsperConfig, expected_returns, luck_analysis, outcome_independence, relabel_esper
from seqrl.diagnostics.report import diagnose
from seqrl.evaluation.collect import collect


@pytest.fixture(scope="module")
def gamble(tmp_path_factory):
    _, data = collect("seqrl/Gamble-v0", "random", 1000, str(tmp_path_factory.mktemp("g") / "d"), seed=0, num_envs=8)
    return data


def arrays(data):
    acts = np.array([int(e["actions"][0]) for e in data.episodes])
    rew = np.array([float(e["rewards"][0]) for e in data.episodes])
    return acts, rew


@pytest.mark.slow
def test_esper_clusters_ignore_the_chance_outcome(gamble):
    acts, rew = arrays(gamble)
    relabelled, clusters = relabel_esper(gamble, EsperConfig(steps=600))
    assert outcome_independence(clusters, (rew > 0).astype(float), acts) < 0.05
    for c in np.unique(clusters):  # a cluster is a choice of arm, whatever the arm then paid
        assert len(np.unique(acts[clusters == c])) == 1
    label = np.array([e["returns_to_go"][0] for e in relabelled.episodes])
    assert label[acts == 0].mean() == pytest.approx(-3.5, abs=0.6)  # 0.1 * 10 + 0.9 * -5
    assert label[acts == 1].mean() == pytest.approx(1.0, abs=0.2)


def test_expected_returns_from_counts_by_hand():
    def ep(s, a, r):
        return {"observations": np.eye(2, dtype=np.float32)[[s]], "actions": np.array([a]),
                "rewards": np.array([r], np.float32), "terminations": np.array([True]),
                "truncations": np.array([False])}

    data = Episodes([ep(0, 0, 10.0), ep(0, 0, -5.0), ep(0, 0, -5.0), ep(0, 1, 1.0), ep(1, 0, 3.0)],
                    {"action_space": {"type": "Discrete", "n": 2}})
    np.testing.assert_allclose(expected_returns(data)[:, 0], [0.0, 0.0, 0.0, 1.0, 3.0], atol=1e-6)


def test_luck_analysis_on_the_gamble(gamble):
    luck = luck_analysis(gamble)
    assert luck["top_share_above_expectation"] == 1.0  # every +10 is luck
    assert luck["most_over_represented_action"] == 0
    assert 0.5 < luck["chance_share_of_rtg_variance"] < 0.9


@pytest.mark.slow
def test_diagnose_report(tmp_path):
    cfg = DiagnoseConfig(env="seqrl/Gamble-v0", collect_episodes=400, steps=150, episodes=40, relabel="expected",
                         out=str(tmp_path / "diag"))
    report = diagnose(cfg)
    saved = json.loads((tmp_path / "diag" / "report.json").read_text())
    assert saved["oracle_return"] == pytest.approx(1.0) and saved["oracle_worst_return"] == pytest.approx(-3.5)
    assert set(saved["methods"]) == {"naive", "expected"}
    for m in saved["methods"].values():
        assert set(m) >= {"targets", "achieved_mean", "achieved_std", "calibration_error", "best_achieved"}
        assert len(m["targets"]) == len(m["achieved_mean"]) == 7
    assert "return conditioning" in report["verdict"]
    assert (tmp_path / "diag" / "report.md").read_text().startswith("# Return-conditioning diagnosis")
    assert (tmp_path / "diag" / "calibration.png").read_bytes()[:4] == b"\x89PNG"
