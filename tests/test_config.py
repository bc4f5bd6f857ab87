"""``edge.toml`` declared once: the reference page, the validation and the command line
all come from the section dataclasses of ``edge.service.config``."""
from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from edge.service.config import BOUNDS, CHOICES, SECTIONS, ConfigError, EdgeConfig, example_toml, parse_config

ROOT = Path(__file__).resolve().parents[1]


def test_the_reference_page_is_the_example_the_definitions_give():
    page = (ROOT / "docs" / "config.md").read_text()
    block = re.search(r"```toml\n(.*?)```", page, re.S)
    assert block, "docs/config.md holds no toml block"
    assert block.group(1) == example_toml(), "docs/config.md drifted: write `neurit-edge example-config` into it"


def test_every_key_has_help_and_the_example_parses_back_to_the_defaults():
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            assert f.metadata.get("help"), f"{section}.{f.name} has no help"
    assert parse_config(tomllib.loads(example_toml())) == EdgeConfig()


def test_choices_and_bounds_come_from_the_declarations():
    assert CHOICES[("pipeline", "direction")] == ("model", "heading", "fused")
    assert CHOICES[("power", "source")][-1] == "none"
    assert BOUNDS[("ros2", "domain_id")] == (0, 232)
    with pytest.raises(ConfigError, match=r"ros2.domain_id must be between 0 and 232, got 300"):
        parse_config({"ros2": {"domain_id": 300}})
    with pytest.raises(ConfigError, match="power.source must be one of auto, ina3221, tegrastats, rapl, none"):
        parse_config({"power": {"source": "hall"}})


def test_the_command_lines_choices_are_the_configs():
    """``profile --power none`` is a choice because power.source has it; a value the
    configuration does not know is refused by argparse, naming the choices."""
    result = subprocess.run([sys.executable, "-m", "edge.cli", "profile", "--bundle", "x", "--power", "hall"],
                            capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert result.returncode == 2 and "'auto', 'ina3221', 'tegrastats', 'rapl', 'none'" in result.stderr
    result = subprocess.run([sys.executable, "-m", "edge.cli", "example-config"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert result.returncode == 0 and result.stdout == example_toml()
