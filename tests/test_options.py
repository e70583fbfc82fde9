"""The proxy's options are declared once (principle 10): the argparse flags, the configuration
built from them and the options page all come from `ProxyConfig`'s fields."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from proxy.cli import _parser, main
from proxy.config import ProxyConfig, options_page
from proxy.errors import ConfigError
from proxy.guidance.profiles import NAMES as PROFILES
from proxy.guidance.replacement import MODES
from proxy.options import declared, from_args

PAGE = Path(__file__).resolve().parent.parent / "docs" / "proxy-options.md"


def _config(*argv: str) -> ProxyConfig:
    return from_args(ProxyConfig, _parser().parse_args(["serve", *argv]))


def test_the_options_page_is_the_one_generated_from_the_declarations():
    assert PAGE.read_text() == options_page(), "docs/proxy-options.md drifted: python -m proxy.config > " + str(PAGE)


def test_every_field_but_the_backoff_is_an_option_with_a_flag_in_serve_help():
    names = {f.name for f, _ in declared(ProxyConfig)}
    assert names == {f.name for f in dataclasses.fields(ProxyConfig)} - {"reconnect_backoff"}
    helptext = _parser()._subparsers._group_actions[0].choices["serve"].format_help()
    for flag in ("--upstream", "--record", "--record-max-bytes", "--tolerance-floor", "--relay-tracebacks"):
        assert flag in helptext and flag in PAGE.read_text()


def test_the_declared_choices_are_the_ones_the_guidance_knows():
    choices = {f.name: opt.choices for f, opt in declared(ProxyConfig)}
    assert choices["profile"] == PROFILES
    assert choices["replace"] == MODES


def test_defaults_from_the_command_line_are_the_dataclass_defaults():
    assert _config("--upstream", "ws://h:1") == ProxyConfig(upstreams=("ws://h:1",))


def test_flags_become_typed_fields():
    config = _config("--upstream", "ws://a:1", "--upstream", "ws://a:1", "--port", "0", "--tolerance-floor", "0.02",
                     "--stats", "s.json", "--record", "rec", "--record-max-bytes", "2G", "--relay-tracebacks",
                     "--max-sessions", "3", "--robot-joints", "j1,j2", "--profile", "joint", "--robot-model", "a.xml")
    assert config.upstreams == ("ws://a:1", "ws://a:1")
    assert config.port == 0 and config.tolerance_floor == pytest.approx(0.02)
    assert config.record_dir == "rec" and config.record_max_bytes == 2 * 2**30
    assert config.relay_tracebacks is True and config.max_sessions == 3
    assert config.robot_joints == ("j1", "j2")


def test_configs_are_keyword_only():
    with pytest.raises(TypeError):
        ProxyConfig(("ws://h:1",))  # type: ignore[misc]


def test_a_value_outside_the_declared_choices_is_refused_naming_them():
    with pytest.raises(ConfigError, match="--acceptance 'wide' is unknown; choose one of range_and_scatter, scatter"):
        ProxyConfig(upstreams=("ws://h:1",), acceptance="wide")


@pytest.mark.parametrize("argv", [["serve", "--profile", "nope", "--upstream", "ws://h:1"],
                                  ["serve", "--port", "x", "--upstream", "ws://h:1"],
                                  ["serve", "--record-max-bytes", "12Q", "--upstream", "ws://h:1"]])
def test_a_malformed_flag_is_a_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert "usage:" in capsys.readouterr().err


def test_an_inconsistent_configuration_is_a_usage_error(capsys):
    assert main(["serve"]) == 2
    assert "at least one --upstream" in capsys.readouterr().err
