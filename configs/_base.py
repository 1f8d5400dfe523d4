"""What every config dataclass shares."""
from __future__ import annotations

from dataclasses import asdict, fields, replace


class Overridable:
    """`cfg.override(name=value, ...)`: a copy with those fields changed; an unknown name is a
    KeyError that says which."""

    def override(self, **kw):
        names = {f.name for f in fields(self)}
        bad = set(kw) - names
        if bad:
            raise KeyError(f"unknown {type(self).__name__} setting(s): {', '.join(sorted(bad))}")
        return replace(self, **kw)

    def to_dict(self) -> dict:
        return asdict(self)
