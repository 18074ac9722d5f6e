"""The package's Jinja2 templates (``cloud/templates``) and their filters, shared by the
dashboard's pages and the API's HTML report."""

from __future__ import annotations

import datetime as dt
from typing import Any

from jinja2 import Environment, PackageLoader, select_autoescape


def _when(t: float | None) -> str:
    if t is None:
        return "–"
    return dt.datetime.fromtimestamp(float(t), dt.UTC).strftime("%Y-%m-%d %H:%M UTC")


def _num(v: Any, digits: int = 1) -> str:
    if v is None:
        return "–"
    return f"{float(v):,.{digits}f}"


env = Environment(
    loader=PackageLoader("flocktwin.cloud", "templates"), autoescape=select_autoescape(), auto_reload=False
)
env.filters["when"] = _when
env.filters["num"] = _num


def render_string(name: str, **ctx: Any) -> str:
    return env.get_template(name).render(**ctx)


