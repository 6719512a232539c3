"""The package's shape (issue 15's rules): modules small enough to read in one sitting, and
every ``__all__`` name defined (``from module import *`` never raises)."""

from __future__ import annotations

import importlib
import pathlib
import pkgutil

import eventgem_jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
MAX_LINES = 600


def test_no_module_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in sorted((ROOT / "eventgem_jax").rglob("*.py"))
            + sorted((ROOT / "weights_convert").rglob("*.py"))
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_every_all_entry_exists():
    missing = []
    for info in pkgutil.walk_packages(eventgem_jax.__path__, "eventgem_jax."):
        if info.name.endswith("__main__"):  # runs the command line on import
            continue
        mod = importlib.import_module(info.name)
        missing += [f"{info.name}.{n}" for n in getattr(mod, "__all__", ()) if not hasattr(mod, n)]
    assert not missing
