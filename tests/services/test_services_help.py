"""The ``--config`` help of the commands names the self-adaptive configs (served or not)."""

import argparse

import pytest

from services.cli import build_parser


@pytest.fixture(autouse=True)
def _wide(monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")  # no line breaks inside the help (or its hyphens)


def _help(*path: str) -> str:
    parser = build_parser()
    for name in path:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return " ".join(parser.format_help().split())


@pytest.mark.parametrize("path", [("rollout",), ("control",), ("bench",)])
def test_config_help_lists_the_adaptive_configs(path):
    text = _help(*path)
    assert "agnostic, eb<B>, eb<B>-ef<F>, or the self-adaptive ad<B>, ad<B>-ef<F>" in text


@pytest.mark.parametrize("path", [("pretrain",), ("offline", "inspect")])
def test_offline_config_help_says_adaptive_configs_are_not_served(path):
    text = _help(*path)
    assert "agnostic, eb<B>, eb<B>-ef<F>" in text and "ad<B>, ad<B>-ef<F>" in text
    assert "not served" in text or "cannot label them" in text
