"""Checks of the options a user gives, run where they are parsed.

The command (cli.py), the API (api.py) and the converters call the same checks, so `--samples 0`
and `samples=0` are refused alike: one line naming the option as the caller wrote it (`--samples`
on the command line, `samples=` in Python), before anything is loaded or written.

Every check returns the value it accepted, normalised (an int, a float, a dict of str)."""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Iterable, Mapping

from .errors import SurgeryError


class OptionError(SurgeryError):
    """An option or keyword outside what it accepts (exit code 2, nothing written)."""


def label(key: str, cli: bool) -> str:
    """How the caller wrote the option: `--max-bytes` for the command, `max_bytes=` for the API."""
    return "--" + key.replace("_", "-") if cli else key + "="


def _fail(name: str, value: object, why: str, error: type[SurgeryError]) -> SurgeryError:
    sep = "" if name.endswith("=") else " "
    return error(f"{name}{sep}{value!r}: {why}")


def integer(value: object, name: str, *, minimum: int | None = None, error: type[SurgeryError] = OptionError) -> int:
    """An integer (not a bool, not a float) of at least `minimum`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise _fail(name, value, "must be an integer", error)
    if minimum is not None and value < minimum:
        raise _fail(name, value, f"must be at least {minimum}", error)
    return int(value)


def count(value: object, name: str, *, error: type[SurgeryError] = OptionError) -> int:
    """A count of at least 1: a check on no sample cannot fail, so it must not run."""
    return integer(value, name, minimum=1, error=error)


def seed(value: object, name: str, *, error: type[SurgeryError] = OptionError) -> int:
    """A seed: an integer >= 0 (numpy's generators refuse negative seeds)."""
    return integer(value, name, minimum=0, error=error)


def non_negative(value: object, name: str, *, error: type[SurgeryError] = OptionError) -> float:
    """A finite real number >= 0 (a tolerance, a noise size): a negative tolerance fails every comparison."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise _fail(name, value, "must be a number", error)
    if not math.isfinite(float(value)) or value < 0:
        raise _fail(name, value, "must be a finite number >= 0", error)
    return float(value)


def flag(value: object, name: str, *, error: type[SurgeryError] = OptionError) -> bool:
    """True or False: a string such as "no" would be true."""
    if not isinstance(value, bool):
        raise _fail(name, value, "must be True or False", error)
    return value


def choice(value: object, name: str, choices: Iterable[str], *, error: type[SurgeryError] = OptionError) -> str:
    options = list(choices)
    if not isinstance(value, str) or value not in options:
        raise _fail(name, value, f"choose {', '.join(options[:-1])} or {options[-1]}", error)
    return value


def name(value: object, what: str, *, error: type[SurgeryError] = OptionError) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(what, value, "must be a non-empty string", error)
    return value


def names(values: object, what: str, *, error: type[SurgeryError] = OptionError) -> list[str]:
    """Distinct non-empty strings (input names, unit ids)."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        raise _fail(what, values, "must be a list of names", error)
    out = [name(v, what, error=error) for v in values]
    twice = sorted({v for v in out if out.count(v) > 1})
    if twice:
        raise _fail(what, out, f"{twice[0]!r} is listed twice", error)
    return out


def one_to_one(
    mapping: object, what: str, left: str, right: str, *, error: type[SurgeryError] = OptionError
) -> dict[str, str]:
    """A mapping of names to names, at most once per name on either side: pairing one layer (or port)
    with two others would let the last one win silently."""
    if mapping is None:
        return {}
    if not isinstance(mapping, Mapping):
        raise _fail(what, mapping, f"must be a mapping of {left} to {right}", error)
    seen: dict[str, str] = {}
    for k, v in mapping.items():
        name(k, what, error=error)
        name(v, what, error=error)
        if v in seen:
            raise error(f"{what}: {right} {v!r} is paired twice ({left} {seen[v]!r} and {k!r})")
        seen[v] = k
    return {str(k): str(v) for k, v in mapping.items()}


def items(
    values: Iterable[str], flag_name: str, left: str = "NAME", right: str = "VALUE", *, unique: bool = True
) -> dict[str, str]:
    """Repeated NAME=VALUE arguments of the command as a dict; with `unique`, each name on either
    side at most once (`--pair fc1=fc1 --pair fc1=out` is refused, not decided by the last one)."""
    out: dict[str, str] = {}
    for item in values:
        if "=" not in item:
            raise OptionError(f"{flag_name} {item!r}: write it as NAME=VALUE ({left}={right})")
        k, v = item.split("=", 1)
        if not k:
            raise OptionError(f"{flag_name} {item!r}: the name before '=' is empty")
        if k in out:
            raise OptionError(f"{flag_name} {item!r}: {left} {k!r} is given twice ({k}={out[k]} and {item})")
        if unique:
            if not v:
                raise OptionError(f"{flag_name} {item!r}: the name after '=' is empty")
            for k2, v2 in out.items():
                if v2 == v:
                    raise OptionError(f"{flag_name} {item!r}: {right} {v!r} is given twice ({k2}={v2} and {item})")
        out[k] = v
    return out


def max_bytes(value: object, name: str, *, error: type[SurgeryError] = OptionError) -> int | None:
    """A byte limit: None (the default, 80% of memory) or a positive integer."""
    return None if value is None else integer(value, name, minimum=1, error=error)


BYTE_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
_SIZE = re.compile(r"\s*(\d+(?:\.\d+)?)\s*([KMGT]?)(?:i?B)?\s*", re.IGNORECASE)


def byte_size(value: object, name: str, *, error: type[SurgeryError] = OptionError) -> int | None:
    """A memory size: None (the default), a positive integer of bytes, or a string of bytes with an
    optional unit in powers of 1024: 512M, 2G, 1.5GiB, 800000."""
    if value is None:
        return None
    if isinstance(value, str):
        m = _SIZE.fullmatch(value)
        if not m:
            raise _fail(name, value, "write a number of bytes with an optional K, M, G or T (e.g. 512M, 2G)", error)
        value = int(float(m[1]) * BYTE_UNITS[m[2].upper()])
    return integer(value, name, minimum=1, error=error)


def verification(*, samples: object, seed_value: object, atol: object, rtol: object, cli: bool = False) -> tuple:
    """The options of a verification: (samples or None for the default, seed, atol, rtol)."""
    n = None if samples is None else count(samples, label("samples", cli))
    return (
        n,
        seed(seed_value, label("seed", cli)),
        non_negative(atol, label("atol", cli)),
        non_negative(rtol, label("rtol", cli)),
    )


INITS = ("preserve", "keep", "clone")
PAIRINGS = ("ids", "names", "auto")


def surgery(
    *,
    init: object,
    noise: object,
    pairing: object,
    rename: object,
    pairs: object,
    max_bytes_value: object,
    cli: bool = False,
) -> tuple[dict[str, str], dict[str, str]]:
    """The options of a plan (not its verification): returns (rename, pairs), checked one to one."""
    choice(init, label("init", cli), INITS)
    noise_size = non_negative(noise, label("noise", cli))
    if noise_size and init != "clone":
        raise _fail(label("noise", cli), noise, "noise is for --init clone only", OptionError)
    choice(pairing, label("pairing", cli), PAIRINGS)
    max_bytes(max_bytes_value, label("max_bytes", cli))
    return (
        one_to_one(rename, label("rename", cli), "new port", "old port"),
        one_to_one(pairs, label("pair", cli) if cli else "pairs=", "old layer", "new layer"),
    )
