"""benchmarks.table1: Table 1 from eval.py run dirs, with scene-bootstrap intervals and paired changes."""

import json

import pytest

from benchmarks import table1


def _run(d, attack, error, benign, vr=0.0):
    d.mkdir(parents=True)
    scenes = ["s1", "s1", "s2", "s3"]
    records = {
        "scene": scenes,
        "agents": [1.0, 1.0, 2.0, 1.0],
        **{m: [e * a for e, a in zip(error, [1.0, 1.0, 2.0, 1.0], strict=True)] for m in table1.METRICS},
        "benign/minADE_5": [b * a for b, a in zip(benign, [1.0, 1.0, 2.0, 1.0], strict=True)],
    }
    (d / "records.json").write_text(json.dumps({attack: records}))
    (d / "robustness.json").write_text(
        json.dumps({attack: {"VR": vr, "PI-ADE_5": 5.0, "benign/PI-ADE_5": 4.0}})
    )


def test_table1_change_is_the_ratio_to_the_benign_prediction_of_the_same_scenes(tmp_path):
    _run(tmp_path / "a", "none", [2.0, 2.0, 2.0, 2.0], [2.0, 2.0, 2.0, 2.0])
    _run(tmp_path / "b", "opt_init", [3.0, 1.0, 3.0, 4.0], [1.0, 3.0, 2.0, 2.0], vr=0.01)
    out = table1.table("trajectron_nuscenes_map", [tmp_path / "a", tmp_path / "b"], replicates=300)
    assert list(out["rows"]) == ["none", "opt_init"]
    row = out["rows"]["opt_init"]
    # agent-weighted: attacked (3 + 1 + 6 + 4) / 5 = 2.8, benign (1 + 3 + 4 + 2) / 5 = 2.0
    assert row["minADE_5"]["value"] == pytest.approx(2.8)
    assert row["minADE_5_change"]["value"] == pytest.approx(0.4)
    assert row["minADE_5"]["scenes"] == 3 and row["VR"] == 0.01
    assert out["paper"]["opt_init"][0] == 3.20  # Trajectron++ with map
    text = table1.markdown(out)
    assert "| opt_init | 2.800 [" in text and "| 40.0 % [" in text


def test_table1_refuses_runs_without_records_or_with_an_attack_twice(tmp_path):
    _run(tmp_path / "a", "none", [1.0] * 4, [1.0] * 4)
    _run(tmp_path / "b", "none", [1.0] * 4, [1.0] * 4)
    with pytest.raises(SystemExit, match="also in another run dir"):
        table1.load_runs([tmp_path / "a", tmp_path / "b"])
    (tmp_path / "b" / "records.json").unlink()
    with pytest.raises(SystemExit, match="eval.records=true"):
        table1.load_runs([tmp_path / "b"])


@pytest.mark.parametrize(
    ("victim", "key"),
    [
        ("agentformer_small_dlow_nuscenes_map", "agentformer_map"),
        ("agentformer_small_dlow_nuscenes_nomap", "agentformer_nomap"),
        ("trajectron_nuscenes_nomap", "trajectron_nomap"),
        ("lstm_nuscenes", None),
    ],
)
def test_table1_finds_the_papers_row_of_each_victim(victim, key):
    assert table1.paper_key(victim) == key


def test_combined_table_checks_the_papers_order_and_vr_per_victim(tmp_path):
    """--combine: one table over the victims' table1.json, and per victim whether Opt-init's increase is
    above search*'s and AdvDO's VR within 1 %: the victim where either fails is the one flagged."""
    tables = []
    for victim, star_error, vr in (("agentformer_small_dlow_nuscenes_map", 2.4, 0.0), ("v_nomap", 3.6, 0.02)):
        _run(tmp_path / victim / "a", "none", [2.0] * 4, [2.0] * 4)
        _run(tmp_path / victim / "b", "search_star", [star_error] * 4, [2.0] * 4)
        _run(tmp_path / victim / "c", "opt_init", [3.0] * 4, [2.0] * 4, vr=vr)
        out = table1.table(victim, [tmp_path / victim / d for d in "abc"], replicates=50)
        path = tmp_path / victim / "table1.json"
        path.write_text(json.dumps(out))
        tables.append(path)
    table1.main(["--combine", *map(str, tables), "--out", str(tmp_path / "all")])
    text = (tmp_path / "all" / "all_victims.md").read_text()
    ok, bad = (line for line in text.splitlines() if line.startswith("- "))
    assert "order holds" in ok and "(<= 1 %)" in ok and "3.39 / 5.75" in text  # the paper's AF-map Opt-init
    # the paper's planning-aware and Motion / Interaction rows of AgentFormer with map, beside ours
    assert "| opt_init | 5.000 |" in text and "2.05 / 3.81 / 32.9 % / 29.0 % |" in text
    assert "8.12 / 2.03 |" in text
    assert "order **fails**" in bad and "VR 2.0 % (**>** 1 %)" in bad
    with pytest.raises(SystemExit):
        table1.main(["--combine", str(tmp_path / "missing.json")])
