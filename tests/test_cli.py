import subprocess
import sys

import pytest
from click.testing import CliRunner

from uscenes_tools.cli import COMMANDS, cli
from uscenes_tools.errors import format_stamp
from uscenes_tools.sessions import parse_sessions


def test_top_level_help_lists_every_command():
    result = CliRunner().invoke(cli, ["--help"])
    assert result.exit_code == 0
    for name in COMMANDS:
        assert name in result.output


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_help(name):
    result = CliRunner().invoke(cli, [name, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output


def test_open3d_imports_in_a_fresh_interpreter():
    # open3d needs libusb-1.0.so.0; the project preloads the copy from libusb-package.
    code = "from uscenes_tools._open3d import o3d; o3d.t.geometry.RaycastingScene()"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_toolkit_imports_without_torch():
    code = (
        "import sys, importlib; sys.modules['torch'] = None\n"
        "for m in ['uscenes_tools.cli', 'uscenes_tools.config', 'uscenes_tools.geometry']:\n"
        "    importlib.import_module(m)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_parse_sessions():
    assert parse_sessions("4") == (4,)
    assert parse_sessions("2,3,5-8") == (2, 3, 5, 6, 7, 8)
    assert parse_sessions("all") == (2, 3, 4, 5, 6, 7, 8)
    with pytest.raises(ValueError, match="unknown session 9"):
        parse_sessions("9")


def test_format_stamp_is_exact():
    assert format_stamp(1716815835840639990) == "1716815835.840639990"
    assert format_stamp(-5) == "-0.000000005"
