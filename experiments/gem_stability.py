"""Max error of the float32 ``gem`` against float64 over the tests' grid of p and inputs.

    PYTHONPATH=$PWD python experiments/gem_stability.py [--out experiments/results/gem_stability.md]

Uses the inputs, the float64 reference and the error measures of ``tests/test_gem.py``
(layernorm-like tokens; an underflow set with channels at or below eps everywhere; tokens up
to 1000), and, for comparison, the naive ``mean(clamp(x, eps) ** p) ** (1/p)`` the package
used before: for each p the worst case over the inputs, and whether everything was finite.
"""

from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _tests_module():
    sys.path.insert(0, str(ROOT / "tests"))  # test_gem imports conftest
    spec = importlib.util.spec_from_file_location("test_gem", ROOT / "tests" / "test_gem.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def naive(x, p, eps=1e-6):
    return jnp.mean(jnp.maximum(x, eps) ** p, axis=(-3, -2)) ** (1.0 / p)


@jax.jit
def _naive_parts(x, p):
    return naive(x, p), jax.jacfwd(lambda q: naive(x, q))(p), jax.grad(lambda y: jnp.sum(naive(y, p)))(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    T = _tests_module()
    ps = T.P_GRID + [50.0, 100.0]
    lines = ["| p | value rel. err | dG/dp err | dG/dx err | finite | naive form: finite | naive value rel. err |",
             "|---|---|---|---|---|---|---|"]
    worst = {"value": 0.0, "grad_p": 0.0, "grad_x": 0.0}
    for p in ps:
        errs = [T.max_errors(x, p) for x in T.INPUTS.values()]
        row = {k: max(e[k] for e in errs) for k in worst}
        if p <= 20:
            worst = {k: max(worst[k], row[k]) for k in worst}
        fin = all(e["finite"] for e in errs)
        nf, nv = True, 0.0
        for x in T.INPUTS.values():
            v, dp, dx = (np.asarray(t) for t in _naive_parts(jnp.asarray(x), jnp.float32(p)))
            nf &= bool(np.isfinite(v).all() and np.isfinite(dp).all() and np.isfinite(dx).all())
            g = T.gem64(x, p)[0]
            nv = max(nv, float(np.nanmax(np.abs(v - g) / g)) if np.isfinite(v).any() else float("nan"))
        lines.append(f"| {p:g} | {row['value']:.2e} | {row['grad_p']:.2e} | {row['grad_x']:.2e} | {fin} | {nf} | "
                     f"{nv:.2e} |")
    head = [f"GeM float32 vs float64 (jax {jax.__version__}, {jax.default_backend()}); worst over p in [1, 20]: "
            f"value {worst['value']:.2e}, dG/dp {worst['grad_p']:.2e}, dG/dx {worst['grad_x']:.2e}", ""]
    text = "\n".join(head + lines) + "\n"
    sys.stdout.write(text)
    if a.out:
        pathlib.Path(a.out).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
