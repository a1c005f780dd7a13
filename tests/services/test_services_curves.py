"""``passive-rl curves`` from metrics files."""

import json

import numpy as np

from services.cli import main
from services.curves import rolling


def _run(tmp_path, name, successes):
    d = tmp_path / name
    d.mkdir()
    rows = [
        {
            "kind": "episode",
            "env_steps": 100 * (i + 1),
            "success": s,
            "terminated": True,
            "violation_force": not s,
            "violation_tank": False,
            "violation_flow": False,
        }
        for i, s in enumerate(successes)
    ]
    rows.append({"kind": "eval", "env_steps": 100 * len(successes), "mean_success": 1.0})
    (d / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    return d


def test_curves_plot_and_summary(tmp_path, capsys):
    a = _run(tmp_path, "agnostic", [False] * 30 + [True] * 20)
    b = _run(tmp_path, "eb8", [False] * 50)
    out = tmp_path / "curves.png"
    assert main(["curves", str(a), str(b), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "agnostic: 50 episodes, 5000 env steps, success over the last 20 episodes 100 %" in text
    assert "eb8: 50 episodes" in text and "0 %" in text
    assert out.stat().st_size > 10_000


def test_curves_bad_input(tmp_path, capsys):
    assert main(["curves", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "no metrics.jsonl" in capsys.readouterr().err


def test_rolling():
    np.testing.assert_allclose(rolling([1, 0, 1, 1], window=2), [1, 0.5, 0.5, 1])


def test_sweep_curves_mean_over_seeds(tmp_path):
    import pytest

    from services.curves import plot_sweep_curves

    sweep = tmp_path / "sweep"
    for config, seeds in {"eb8": ([True] * 50, [False] * 50), "agnostic": ([True] * 50,)}.items():
        (sweep / config).mkdir(parents=True)
        for k, successes in enumerate(seeds):
            _run(sweep / config, f"seed{k}", successes)
    (sweep / "summary.csv").write_text("config\n")  # other files are ignored
    out = tmp_path / "curves.png"
    summary = plot_sweep_curves(sweep, out)
    assert list(summary) == ["agnostic", "eb8"]  # the paper's order
    assert summary["agnostic"] == {"seeds": 1, "final_success": 1.0}
    assert summary["eb8"] == {"seeds": 2, "final_success": 0.5}
    assert out.stat().st_size > 10_000
    with pytest.raises(ValueError, match="is it a sweep dir"):
        plot_sweep_curves(tmp_path / "empty", out)
