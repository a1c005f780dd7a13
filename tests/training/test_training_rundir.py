def test_resume_drops_the_metrics_written_after_the_checkpoint(tmp_path):
    """A run killed without its final checkpoint wrote rows the resume will write again."""
    import json

    from training.rundir import RunDir

    run = RunDir(tmp_path)
    rows = [{"kind": "episode", "episode": e, "env_steps": 50 * e} for e in range(1, 6)]
    rows.insert(2, {"kind": "eval", "updates": 100})
    rows.append({"kind": "eval", "updates": 200})
    text = "".join(json.dumps(r) + "\n" for r in rows) + '{"kind": "epis'  # torn by the kill
    run.metrics.write_text(text, encoding="utf-8")
    assert run.trim_metrics({"episodes": 3, "updates": 150}) == 4
    kept = [json.loads(line) for line in run.metrics.read_text(encoding="utf-8").splitlines()]
    assert [r.get("episode", r.get("updates")) for r in kept] == [1, 2, 100, 3]
    assert run.trim_metrics({"episodes": 3, "updates": 150}) == 0  # nothing more to drop
