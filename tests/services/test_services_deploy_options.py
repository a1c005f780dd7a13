"""``passive-rl serve`` and ``control`` take their options from their settings dataclasses:
no option given is the dataclass's defaults, each option sets its field, the shared ones read
alike in both (no processes here)."""

from __future__ import annotations

import argparse

import pytest

from deploy.controller import ControlSettings
from deploy.server import ServeSettings
from services.cli import build_parser
from training.options import from_namespace


def _parser(command: str) -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


def test_control_without_options_is_the_default_settings():
    assert from_namespace(ControlSettings, _parser("control").parse_args([])) == ControlSettings()


def test_control_options_set_their_fields():
    args = _parser("control").parse_args(
        ["--layer", "off", "--policy-rate", "20", "--realtime", "off", "--episodes", "3",
         "--listen", "tcp/127.0.0.1:7500", "--key", "k.key", "--allow-remote"]
    )  # fmt: skip
    settings = from_namespace(ControlSettings, args)
    assert settings == ControlSettings(
        layer=False,
        policy_rate=20.0,
        realtime="off",
        episodes=3,
        listen="tcp/127.0.0.1:7500",
        key="k.key",
        allow_remote=True,
    )
    assert settings.max_action_age_ms == 125.0  # 2.5 policy periods, derived as before
    with pytest.raises(SystemExit):
        _parser("control").parse_args(["--layer", "maybe"])


def test_serve_needs_a_checkpoint_and_defaults_to_its_settings():
    assert from_namespace(ServeSettings, _parser("serve").parse_args(["--checkpoint", "c"])) == (
        ServeSettings(checkpoint="c")
    )
    with pytest.raises(SystemExit):
        _parser("serve").parse_args([])
    with pytest.raises(ValueError, match=r"--reload-s=-1.0 must be >= 0"):
        ServeSettings(checkpoint="c", reload_s=-1.0)
    with pytest.raises(ValueError, match=r"--duration=0.0 must be > 0"):
        ServeSettings(checkpoint="c", duration=0.0)


def test_the_options_both_peers_take_read_the_same_in_both():
    def helps(command: str) -> dict[str, str]:
        return {a.dest: a.help for a in _parser(command)._actions if a.help}

    serve, control = helps("serve"), helps("control")
    for name in ("prefix", "key", "insecure_no_auth", "allow_remote"):
        assert serve[name] == control[name], name
    assert "(required)" in serve["key"] and "experiments only" in serve["insecure_no_auth"]


def test_bad_realtime_names_the_modes():
    with pytest.raises(ValueError, match=r"--realtime='fast' must be auto, on or off"):
        ControlSettings(realtime="fast")  # type: ignore[arg-type]
