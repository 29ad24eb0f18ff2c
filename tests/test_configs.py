"""Every option of every config group composes and resolves with the root configs."""

import pytest
from omegaconf import OmegaConf

from tests.helpers import CONF, compose_config, config_options


def _root_config_using(group: str) -> str:
    for root in ("train", "eval"):
        path = CONF / f"{root}.yaml"
        if path.exists() and f"- {group}:" in path.read_text():
            return root
    raise AssertionError(f"config group {group!r} is not in the defaults of train.yaml or eval.yaml")


@pytest.mark.parametrize("group, option", config_options(), ids=lambda v: str(v))
def test_every_option_composes(group, option, tmp_path):
    cfg = compose_config(_root_config_using(group), [f"{group}={option}"], output_dir=tmp_path)
    container = OmegaConf.to_container(cfg, resolve=True)
    assert container["data"]["hist_len"] > 0
    if "model" in container:
        assert "_target_" in container["model"]


def test_data_keys_models_rely_on():
    for data in ("synthetic", "nuscenes", "eth_ucy"):
        cfg = compose_config("train", [f"data={data}"])
        for key in ("hist_len", "fut_len", "dt", "num_samples", "has_maps"):
            assert key in cfg.data, f"conf/data/{data}.yaml lacks {key}"
