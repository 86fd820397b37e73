"""YAML reading shared by configs, presets and calibration files.

PyYAML implements YAML 1.1, where ``1e12`` (an exponent without a decimal point) is a
string; users write it as a number, so :class:`YamlLoader` resolves it as a float.
"""

from __future__ import annotations

import re
from typing import Any

import yaml


class YamlLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that also reads ``1e12`` as a number (YAML 1.1 wants ``1.0e+12``)."""


YamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def yaml_load(text: str) -> Any:
    """Parse YAML text with :class:`YamlLoader` (safe; exponents without a dot are floats)."""
    return yaml.load(text, Loader=YamlLoader)
