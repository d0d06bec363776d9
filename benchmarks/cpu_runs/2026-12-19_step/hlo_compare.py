"""The optimised XLA program of the default experiment, from one source tree (issue 21).

    python benchmarks/cpu_runs/2026-12-19_step/hlo_compare.py TREE

prints the op census of `jit(vmap(simulate))` (rtz_circle, 1 period, batch 64 over a friction
scale, float32) and writes the HLO text, names and source metadata stripped, to
/tmp/hlo_<old|new>_full.txt, so that two trees' programs can be diffed line by line.
"""

import collections
import re
import sys

tree = sys.argv[1]
sys.path.insert(0, tree)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from smrlc_jax import config  # noqa: E402
from smrlc_jax.sim import simulate  # noqa: E402

cfg = config.load(None, experiment={"periods": 1})
exp = cfg.experiment
s = jnp.linspace(0.5, 1.5, 64)[:, None]
p = cfg.plant_params._replace(b=jnp.asarray(cfg.plant_params.b) * s)
axes = type(p)(*[0 if f == "b" else None for f in p._fields])
run = jax.vmap(lambda pi: simulate(exp, cfg.gains, pi, cfg.nominal_params).metrics, in_axes=(axes,))
txt = jax.jit(run).lower(p).compile().as_text()
ops = collections.Counter()
for line in txt.splitlines():
    m = re.match(r"\s*(?:ROOT )?%?[\w.\-]+ = [^ ]+ (\w[\w\-]*)\(", line)
    if m:
        ops[m.group(1)] += 1
print(sum(ops.values()), sorted(ops.items()))
clean = re.sub(r", metadata=\{[^}]*\}", "", txt)
clean = re.sub(r"%[\w.\-]+", "%x", clean)
with open(f"/tmp/hlo_{'old' if 'oldtree' in tree else 'new'}_full.txt", "w") as f:
    f.write(clean)
