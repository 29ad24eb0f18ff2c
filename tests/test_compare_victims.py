"""benchmarks.compare_victims: two victims' increases under the same attack, paired over the same scenes."""

import json

import numpy as np
import pytest

from benchmarks import compare_victims


def _runs(d, scenes, clean, factor):
    """Run dirs of one victim: `none` and `opt_init`, whose error is `factor` x the clean one per record."""
    agents = np.ones(len(scenes))
    records = {"scene": scenes, "agents": agents.tolist()}
    for attack, f in (("none", 1.0), ("opt_init", factor)):
        run = d / attack
        run.mkdir(parents=True)
        rec = dict(records)
        for metric in compare_victims.METRICS:
            rec[metric] = (f * clean).tolist()
            rec[f"benign/{metric}"] = clean.tolist()
        (run / "records.json").write_text(json.dumps({attack: rec}))
        (run / "robustness.json").write_text(json.dumps({attack: {"VR": 0.0}}))
    return [d / "none", d / "opt_init"]


def _clean(seed, scenes=40, per_scene=6):
    rng = np.random.default_rng(seed)
    names = np.repeat([f"s{i}" for i in range(scenes)], per_scene).tolist()
    return names, np.repeat(rng.uniform(1.0, 4.0, scenes), per_scene) + rng.uniform(
        0, 0.1, scenes * per_scene
    )


def test_difference_of_increases_is_victim_as_minus_victim_bs_paired(tmp_path):
    names, clean_a = _clean(0)
    _, clean_b = _clean(1)
    a = _runs(tmp_path / "a", names, clean_a, 1.5)
    b = _runs(tmp_path / "b", names, clean_b, 1.2)
    rows = compare_victims.compare(a, b, replicates=300)
    assert list(rows) == ["opt_init"]
    e = rows["opt_init"]["minADE_5"]
    assert e["increase_a"]["value"] == pytest.approx(0.5) and e["increase_b"]["value"] == pytest.approx(0.2)
    assert e["difference"]["value"] == pytest.approx(0.3)
    assert e["difference"]["lo"] == pytest.approx(0.3) and e["significant"]  # exact per record: no spread
    gain = 0.5 * clean_a.mean() - 0.2 * clean_b.mean()
    assert e["gain_difference"]["value"] == pytest.approx(gain)
    assert "| opt_init | minADE_5 | +50.0 % [" in compare_victims.markdown("a", "b", rows)
    same = compare_victims.compare(a, _runs(tmp_path / "c", names, clean_b, 1.5), replicates=300)
    assert same["opt_init"]["minFDE_5"]["difference"]["value"] == pytest.approx(0.0, abs=1e-12)
    assert not same["opt_init"]["minFDE_5"]["significant"]


def test_compare_refuses_victims_scored_on_other_scenes(tmp_path):
    names, clean = _clean(0)
    a = _runs(tmp_path / "a", names, clean, 1.5)
    b = _runs(tmp_path / "b", [n.replace("s1", "x1") for n in names], clean, 1.5)
    with pytest.raises(SystemExit, match="same val records"):
        compare_victims.compare(a, b, replicates=50)
    with pytest.raises(SystemExit, match="no attack run by both"):
        compare_victims.compare(a[:1], b[:1], replicates=50)


def test_main_writes_markdown_and_json(tmp_path, capsys):
    names, clean = _clean(0)
    a = _runs(tmp_path / "a", names, clean, 1.4)
    b = _runs(tmp_path / "b", names, clean, 1.1)
    out = tmp_path / "out"
    compare_victims.main(
        ["--a", "map", *map(str, a), "--b", "nomap", *map(str, b), "--out", str(out), "--replicates", "50"]
    )
    saved = json.loads((out / "compare.json").read_text())
    assert saved["a"]["victim"] == "map" and saved["rows"]["opt_init"]["minADE_5"]["significant"]
    assert "map (a) against nomap (b)" in (out / "compare.md").read_text()
    with pytest.raises(SystemExit):
        compare_victims.main(["--a", "map", "--b", "nomap", *map(str, b)])
