import sys, re, collections
tree = sys.argv[1]
sys.path.insert(0, tree)
import jax, jax.numpy as jnp
from smrlc_jax import config
from smrlc_jax.sim import simulate
cfg = config.load(None, experiment={"periods": 1})
exp = cfg.experiment
s = jnp.linspace(0.5, 1.5, 64)[:, None]
p = cfg.plant_params._replace(b=jnp.asarray(cfg.plant_params.b) * s)
axes = type(p)(*[0 if f == "b" else None for f in p._fields])
f = jax.jit(jax.vmap(lambda pi: simulate(exp, cfg.gains, pi, cfg.nominal_params).metrics, in_axes=(axes,)))
txt = f.lower(p).compile().as_text()
ops = collections.Counter()
for line in txt.splitlines():
    m = re.match(r"\s*(?:ROOT )?%?[\w.\-]+ = [^ ]+ (\w[\w\-]*)\(", line)
    if m: ops[m.group(1)] += 1
print(sum(ops.values()), sorted(ops.items()))
clean = re.sub(r", metadata=\{[^}]*\}", "", txt)
clean = re.sub(r"%[\w.\-]+", "%x", clean)
open(f"/tmp/hlo_{'old' if 'oldtree' in tree else 'new'}_full.txt", "w").write(clean)
