"""The self-adaptive configs ``ad<B>`` and ``ad<B>-ef<F>``: parsing, defaults, round trip, order
and the errors (docs/design/ADAPTIVE_TANK.md)."""

from __future__ import annotations

import pytest

from maze.config import CONSTRAINTS, ExperimentConfig, config_order
from passivity import AdaptiveTankParams, TankParams


def test_adaptive_names_are_the_fixed_twins_with_a_rule():
    for name in ("ad8", "ad8-ef7", "ad4.5-ef3"):
        ad = ExperimentConfig.parse(name)
        eb = ExperimentConfig.parse("eb" + name[2:])
        assert ad.name == name
        assert (ad.tank, ad.enforce, ad.force_limit) == (eb.tank, eb.enforce, eb.force_limit)
        assert eb.adaptive is None and isinstance(ad.adaptive, AdaptiveTankParams)
    ad = ExperimentConfig.parse("AD8-EF7 ")
    assert ad.name == "ad8-ef7" and ad.tank == TankParams(8.0, 0.0, -0.7)
    assert ad.enforce == frozenset(CONSTRAINTS)
    assert ad.adaptive.level_free == 0.2 and ad.adaptive.edot_free == pytest.approx(-0.35)
    ad = ExperimentConfig.parse("ad8")
    assert ad.enforce == {"force", "tank"} and ad.adaptive.edot_free == pytest.approx(-0.25)


@pytest.mark.parametrize(
    "config",
    [
        "agnostic",
        "eb8",
        "eb8-ef7",
        "ad8",
        "ad8-ef7",
        "ad0.01",
        {"e_up": 1.0, "adaptive": {}},
        {"e_up": 1.0, "e_low": 0.1, "edot_low": -0.4, "enforce": [], "adaptive": {}},
        {
            "name": "mine",
            "e_up": 3.0,
            "adaptive": {
                "level_free": 0.05,
                "edot_free": -0.1,
                "force_free": 1.0,
                "force_contact": 3.0,
                "memory": 0.0,
            },
        },
    ],
)
def test_round_trip_through_to_dict(config):
    cfg = ExperimentConfig.parse(config)
    d = cfg.to_dict()
    assert ExperimentConfig.parse(d) == cfg
    assert ("adaptive" in d) == (cfg.adaptive is not None)  # fixed configs keep their dict


def test_dict_defaults_follow_the_outer_tank():
    cfg = ExperimentConfig.parse({"e_up": 1.0, "e_low": 0.1, "edot_low": -0.4, "adaptive": {}})
    assert cfg.name == "custom" and cfg.adaptive.level_free == pytest.approx(0.3)
    assert cfg.adaptive.edot_free == pytest.approx(-0.2)
    assert ExperimentConfig.parse("ad0.01").adaptive.level_free == 0.01  # capped at B


@pytest.mark.parametrize(
    "config, match",
    [
        ("ad0", r"config='ad0': budget 0.0 J must be > 0"),
        ("ad8-ef0", r"config='ad8-ef0': flow limit 0.0/10 W must be > 0"),
        ("ad", r"config='ad' is not an experiment name; allowed: .*'ad<B>'"),
        ("ad8-eb7", r"config='ad8-eb7' is not an experiment name; allowed: .*'ad<B>-ef<F>'"),
        ("adaptive8", r"config='adaptive8' is not an experiment name"),
        ({"e_up": 1.0, "adaptive": 0.5}, r"adaptive=0.5 must be a dict"),
        ({"e_up": 1.0, "adaptive": {"lvl": 1}}, r"unknown adaptive keys \['lvl'\]; allowed"),
        ({"e_up": 1.0, "adaptive": {"level_free": 2.0}}, r"level_free=2.0 J .* e_up=1.0"),
        ({"edot_low": -0.5, "adaptive": {"edot_free": -0.6}}, r"edot_free=-0.6 W"),
        ({"edot_low": float("-inf"), "adaptive": {}}, r"edot_low=-inf W: an adaptive tank"),
        ({"adaptive": {"memory": 1.5}}, r"memory=1.5 must be in \[0, 1\)"),
        ({"adaptive": {"force_free": 7.0}}, r"force_free=7.0 N and force_contact=6.0 N"),
    ],
)
def test_bad_adaptive_configs_name_the_value(config, match):
    with pytest.raises(ValueError, match=match):
        ExperimentConfig.parse(config)


def test_rule_is_checked_against_the_tank():
    with pytest.raises(ValueError, match=r"level_free=2\.0"):
        ExperimentConfig(tank=TankParams(1.0), adaptive=AdaptiveTankParams(2.0, -0.1))
    with pytest.raises(ValueError, match="adaptive='yes'"):
        ExperimentConfig(adaptive="yes")


def test_config_order_puts_each_adaptive_config_after_its_fixed_twin():
    names = ["ad8-ef3", "eb8-ef3", "ad10", "eb8", "ad8", "agnostic", "eb8-ef7", "ad8-ef7", "eb4"]
    assert config_order(names) == [
        "agnostic",
        "eb4",
        "eb8",
        "ad8",
        "eb8-ef7",
        "ad8-ef7",
        "eb8-ef3",
        "ad8-ef3",
        "ad10",
    ]
