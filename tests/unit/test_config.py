"""Settings: one declaration per variable, strict parsing, and the README's table in step with the code."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

import pytest

from service.config import Settings, environment_variables, get_settings
from service.errors import ConfigError

README = Path(__file__).resolve().parents[2] / "README.md"


def test_unset_and_empty_variables_give_the_declared_defaults():
    assert get_settings({}) == Settings()
    assert get_settings({name: "" for name in environment_variables().values()}) == Settings()


def test_every_variable_is_read_and_parsed():
    env = {"SCALESCOPE_K": "50", "SCALESCOPE_READ_REQUIRES_KEY": "Yes", "SCALESCOPE_API_KEYS": " a, b ,,",
           "CELERY_BROKER_URL": "redis://h/0", "SCALESCOPE_LOG_LEVEL": "warning", "SCALESCOPE_CELERY_QUEUE": "q2"}
    s = get_settings(env)
    assert (s.k, s.read_requires_key, s.api_keys, s.broker_url, s.log_level, s.celery_queue) == (
        50, True, ("a", "b"), "redis://h/0", "WARNING", "q2")
    assert get_settings({"SCALESCOPE_READ_REQUIRES_KEY": "off"}).read_requires_key is False
    assert get_settings({}).families is True and get_settings({"SCALESCOPE_FAMILIES": "off"}).families is False


@pytest.mark.parametrize("name, raw", [
    ("SCALESCOPE_K", "abc"),
    ("SCALESCOPE_T", "0"),
    ("SCALESCOPE_WORKERS", "-2"),
    ("SCALESCOPE_READ_REQUIRES_KEY", "ture"),  # a typo must not read as false
    ("SCALESCOPE_FAMILIES", "of"),
    ("SCALESCOPE_CELERY_QUEUE", " "),
    ("SCALESCOPE_CELERY_QUEUE", "team a"),
    ("SCALESCOPE_LOG_LEVEL", "loud"),
])
def test_a_bad_value_is_an_error_naming_the_variable(name, raw):
    with pytest.raises(ConfigError, match=name) as info:
        get_settings({name: raw})
    assert info.value.code == "config_invalid"


def test_readme_table_lists_every_variable():
    table = set(re.findall(r"^\| `([A-Z_]+)` \|", README.read_text(), flags=re.M))
    missing = sorted(set(environment_variables().values()) - table)
    assert not missing, f"variables missing from the README's configuration table: {missing}"
    assert len(environment_variables()) == len(fields(Settings))
