"""Every command line exits the same way: 2 for a usage error (argparse's, or flags that do not
go together; for ``reguide-proxy serve``, whatever it refuses at start), 1 for an error met while
running (a message on one line), and a bug is a traceback, never a user error."""

from __future__ import annotations

import pytest

from proxy.cli import main as proxy_main
from robot_client.cli import main as robot_main
from sim_clients.cli import main as sim_main
from stats.cli import main as stats_main


@pytest.mark.parametrize("main, argv", [
    (proxy_main, ["serve", "--port", "nine"]),
    (sim_main, ["cells", "--no-such-flag"]),
    (stats_main, ["mine"]),
    (robot_main, ["run", "--robot", "twin", "--replan-steps", "x"]),
])
def test_a_malformed_command_line_exits_2(main, argv, capsys):
    with pytest.raises(SystemExit) as usage:
        main(argv)
    assert usage.value.code == 2 and "usage:" in capsys.readouterr().err


@pytest.mark.parametrize("main, argv, message", [
    (stats_main, ["show", "/nonexistent/stats.json"], "no such file"),
    (sim_main, ["compare", "/nonexistent/a", "/nonexistent/b"], "/nonexistent/a"),
    (robot_main, ["run", "--robot", "twin", "--server", "ws://127.0.0.1:9", "--prompt", "x", "--ticks", "1"],
     "reguide-robot run"),
])
def test_an_error_met_while_running_exits_1_with_one_line(main, argv, message, capsys):
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_bug_in_a_command_is_a_traceback(monkeypatch):
    import stats.cli

    def broken(args):
        raise IndexError("a bug, not the user's input")

    monkeypatch.setattr(stats.cli, "_show", broken)
    with pytest.raises(IndexError):
        stats_main(["show", "x.json"])
