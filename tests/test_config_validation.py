"""One validation style: choices and ranges in the fields' metadata, checked by
``dreamer_sac.config.check_fields``; every error is one line naming the field and what is allowed."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional, Tuple

import pytest

from dreamer_sac.config import ConfigError, check_fields
from dreamer_sac.presets import Config, resolve


@dataclass
class _Block:
    CONFIG_BLOCK = "toy"
    mode: str = field(default="a", metadata={"choices": ["a", "b"]})
    heads: Tuple[str, ...] = field(default=("x",), metadata={"choices": ["x", "y"], "multiple": True})
    count: int = field(default=1, metadata={"range": ">= 1"})
    rate: float = field(default=0.5, metadata={"range": "(0, 1]"})
    frac: float = field(default=0.0, metadata={"range": "[0, 1)"})
    limit: Optional[int] = field(default=None, metadata={"range": ">= 0"})


@pytest.mark.parametrize("change, message", [
    ({"mode": "c"}, "toy.mode='c': allowed values are ['a', 'b']"),
    ({"heads": ("x", "z")}, "toy.heads=('x', 'z'): allowed values are subsets (no repeats) of ['x', 'y']"),
    ({"heads": ("x", "x")}, "toy.heads=('x', 'x'): allowed values are subsets (no repeats) of ['x', 'y']"),
    ({"count": 0}, "toy.count=0: must be >= 1"),
    ({"rate": 0.0}, "toy.rate=0.0: must be in (0, 1]"),
    ({"frac": 1.0}, "toy.frac=1.0: must be in [0, 1)"),
    ({"limit": -1}, "toy.limit=-1: must be >= 0"),
    ({"count": "3"}, "toy.count='3': expected a number >= 1"),
])
def test_check_fields_names_the_field_and_what_is_allowed(change, message):
    check_fields(_Block())  # the defaults pass, None passes a range
    check_fields(_Block(rate=1.0, frac=0.0, limit=0, heads=("y", "x")))
    with pytest.raises(ConfigError) as err:
        check_fields(dataclasses.replace(_Block(), **change))
    assert str(err.value) == message


def test_every_block_reports_a_bad_value_in_one_line_through_resolve():
    """Each range in a block's metadata is enforced with the --set key in the message."""
    cfg = Config()
    checked = 0
    for block in dataclasses.fields(cfg):
        value = getattr(cfg, block.name)
        if not dataclasses.is_dataclass(value):
            continue
        for f in dataclasses.fields(value):
            spec = f.metadata.get("range")
            if spec is None:
                continue
            bound = float(spec.strip("[(>=< ").split(",")[0])
            bad = bound - 1 if spec[0] in ">[(" else bound + 1
            if isinstance(getattr(value, f.name), int) and not isinstance(getattr(value, f.name), bool):
                bad = int(bad)
            with pytest.raises(ConfigError) as err:
                resolve("dreamer-sac", "debug", [f"{block.name}.{f.name}={bad}"])
            msg = str(err.value)
            assert msg.startswith(f"{block.name}.{f.name}=") and "\n" not in msg, msg
            checked += 1
    assert checked >= 50
