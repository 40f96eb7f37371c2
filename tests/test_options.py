"""CLI options generated from configuration classes (talkface.app.options)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

from talkface.app.cli import DBN_OPTIONS, build_parser
from talkface.app.options import add_config_options, config_from_options, field_help
from talkface.dbn import DBNConfig
from talkface.errors import ParameterError


@dataclass(frozen=True)
class Toy:
    """A toy configuration.

    Parameters
    ----------
    size : (int, int)
        Width and height. Both in cells.
    rate : float
        Cells per second, at 100 %.
    name : str
    a, b : int
        Two counts sharing one line.
    """

    size: tuple[int, int] = (4, 5)
    rate: float = 2.5
    name: str = "x"
    a: int = 1
    b: int = 2


def test_options_take_type_default_and_help_from_the_class():
    ap = argparse.ArgumentParser()
    add_config_options(ap, Toy, {"size": "--size", "rate": "--rate", "a": "--a", "b": "--b"})
    assert config_from_options(Toy, ap.parse_args([]), {"size": 0, "rate": 0}) == Toy()
    args = ap.parse_args(["--size", "7", "8", "--rate", "0.5", "--b", "9"])
    assert config_from_options(Toy, args, {"size": 0, "rate": 0, "b": 0}) == Toy(
        size=(7, 8), rate=0.5, b=9)
    helps = {a.dest: a.help for a in ap._actions}
    assert helps["size"] == "Width and height (default: 4 5)"
    assert helps["rate"] == "Cells per second, at 100 %% (default: 2.5)"  # argparse escaping
    assert helps["a"] == helps["b"].replace("2", "1")
    assert field_help(Toy)["name"] == ""
    ap.format_help()  # the %% escape works


def test_train_options_are_dbnconfig():
    """`talkface train` without options trains DBNConfig(); options map onto its fields and
    its own checks apply."""
    ap = build_parser()
    args = ap.parse_args(["train", "corpus", "-o", "m"])
    assert config_from_options(DBNConfig, args, DBN_OPTIONS) == DBNConfig()
    args = ap.parse_args(["train", "corpus", "-o", "m", "--model", "phmm", "--states", "4", "3",
                          "--max-async", "2", "--iter-embedded", "0"])
    assert config_from_options(DBNConfig, args, DBN_OPTIONS) == DBNConfig(
        kind="phmm", n_states=(4, 3), max_async=2, n_iter_embedded=0)
    with pytest.raises(SystemExit):
        ap.parse_args(["train", "corpus", "-o", "m", "--model", "xhmm"])
    args = ap.parse_args(["train", "corpus", "-o", "m", "--max-async", "-1"])
    with pytest.raises(ParameterError):
        config_from_options(DBNConfig, args, DBN_OPTIONS)
