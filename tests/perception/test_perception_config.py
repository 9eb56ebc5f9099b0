"""The perception section of the configuration: nested defaults, validation with the key's path."""

import pytest

from companion.config import Config, from_dict
from companion.errors import ConfigError
from companion.perception.config import DepthConfig
from companion.perception.model import SHIPPED_MODEL_HW


def test_nested_sections_load_and_keep_defaults():
    cfg = from_dict(Config, {"depth": {"fit": {"mode": "scale_only"}, "edges": {"dilate_radius_px": 3}}})
    assert cfg.depth.fit.mode == "scale_only"
    assert cfg.depth.edges.dilate_radius_px == 3
    assert cfg.depth.filter.ema_alpha == 0.2
    assert cfg.depth.model.input_hw == SHIPPED_MODEL_HW  # the shipped network's fixed input


def test_bad_values_are_named():
    with pytest.raises(ConfigError, match=r"config.depth.model: input_hw must be positive multiples of 14"):
        from_dict(Config, {"depth": {"model": {"input_hw": [300, 406]}}})
    with pytest.raises(ConfigError, match=r"config.depth.fit.mode: must be one of"):
        from_dict(Config, {"depth": {"fit": {"mode": "affine"}}})
    with pytest.raises(ConfigError, match=r"providers must be a non-empty subset"):
        from_dict(Config, {"depth": {"model": {"providers": ["ROCm"]}}})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['alpha'\]"):
        from_dict(Config, {"depth": {"filter": {"alpha": 0.3}}})
    with pytest.raises(ValueError, match="min_range_m < max_range_m"):
        DepthConfig(min_range_m=30.0).validate()
