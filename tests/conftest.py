"""Shared fixtures: the built-in scenes as editable tables."""

import copy
import tomllib
from importlib import resources

import pytest


def builtin_tables(name: str) -> dict:
    text = (resources.files("warpfinger.scenes") / f"{name}.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


@pytest.fixture
def pneunet_tables():
    """The default finger scene as a fresh dict of TOML tables."""
    return copy.deepcopy(builtin_tables("pneunet"))


@pytest.fixture
def cantilever_tables():
    return copy.deepcopy(builtin_tables("cantilever"))
