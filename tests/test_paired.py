"""benchmarks.paired: two eval runs' records compared on the same scenes."""

import json

import numpy as np
import pytest

from benchmarks import paired


def _run(path, errors, scenes):
    path.mkdir(parents=True)
    records = {"scene": scenes, "agents": [1.0] * len(scenes), "minADE_5": list(errors)}
    (path / "records.json").write_text(json.dumps({"none": records}))
    return path


def test_paired_reports_the_difference_model_minus_reference_and_the_width_ratio_of_two_settings(tmp_path):
    rng = np.random.default_rng(0)
    scenes = [f"s{i // 3}" for i in range(60)]
    level = np.repeat(rng.normal(3.0, 1.0, 20), 3)  # scene difficulty, shared by both models
    reference = _run(tmp_path / "b", level, scenes)
    model = _run(tmp_path / "a", level + 0.1 + rng.normal(0, 0.05, 60), scenes)  # 0.1 worse, little noise
    noisy = _run(tmp_path / "a2", level + 0.1 + rng.normal(0, 0.5, 60), scenes)  # the same, noisier
    out = paired.main(
        [str(model), str(reference), "--against", str(noisy), str(reference), "--metrics", "minADE_5"]
    )
    m = out["metrics"]["minADE_5"]
    assert m["difference"]["value"] == pytest.approx(0.1, abs=0.03)
    assert m["relative_change"]["value"] == pytest.approx(m["difference"]["value"] / m["reference"]["value"])
    assert out["width_ratio"]["minADE_5"] < 0.5  # the low-noise pair's interval is the narrower one
    with pytest.raises(SystemExit, match="no records of attack 'opt_init'"):
        paired.main([str(model), str(reference), "--attack", "opt_init"])
