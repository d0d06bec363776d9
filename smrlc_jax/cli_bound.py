"""``smrlc bound``: the error bound of the theorem (Sec. 2.3) for a config and gains.

    smrlc bound [--config PATH] [--convention paper|typofix|sound] [--lambda ...] [--gamma ...]
                [--K ...] [--Q ...] [--sigma-s X] [--L0 X --L1 X --L2 X] [--lambda-max-M X]
                [--json]

Gains are comma-separated diagonals (one value per joint, or one value for all joints) that
override the config's. L0, L1, L2 and λ_max(M) come from the options ("given"), else from the
config's ``[bound]`` table with the source recorded there (``tuned.toml`` from ``smrlc tune``
has one: the constants and sources its bound used, so that this command gives tune's number;
``--refit`` ignores the table), else they are fitted from the config's true plant, trajectory
and disturbance model (``smrlc_jax.condition3``: the definition of d, the box of states and
what the fit does and does not cover are in its docstring); any that are known are held while
the others are fitted. The number comes from ``bound_inputs.evaluate``, which ``smrlc tune``
and ``smrlc sweep`` use too. The boundary-layer offset Σ q_i δ_i enters when the
config's reaching law is "boundary". σ_S (and c for ``sound``) are optimised unless given.

Output: a human summary, or with ``--json`` one object with the keys of
``theorem.bound_report`` (convention, valid, R, R_positive_definite, sigma_d, sigma_tau,
sigma_beta, gamma, epsilon, ultimate_bound, sigma_s, note; c and rho for ``sound``) and
``inputs`` (every number used, each with its ``source``: for L0, L1, L2 and λ_max(M) "given",
"illustrative" or "fitted" with their ``unit`` and a ``detail``; for gains "given" or "config";
σ_S and c "optimised" unless given), ``unit`` (of the ultimate bound), ``fitted`` (names of
the inputs fitted by this run), ``fit`` (how they were fitted, or null),
``box_check``, ``slow_pole`` and ``config``. When R is not positive definite, gamma is 0 and
ultimate_bound is null. Bad input (negative or zero gains, negative L, a wrong number of
entries) exits with status 2 and a message naming the option.
"""

from __future__ import annotations

import json
import math

import numpy as np

from smrlc_jax.validate import ConfigError

GAIN_FLAGS = {"lambda_": ("Lambda", "--lambda"), "gamma_": ("Gamma", "--gamma"),
              "K": ("K", "--K"), "Q": ("Q", "--Q")}  # fmt: skip
"""argparse dest -> (gain name, option)."""


def add_arguments(p) -> None:
    p.add_argument("--config", help="experiment TOML (default: the embedded rtz_circle.toml)")
    p.add_argument(
        "--convention",
        choices=["paper", "typofix", "sound"],
        default="sound",
        help="reading of the proof (docs/theory.md §5): the printed algebra, typos fixed, or a "
        "valid proof (default sound)",
    )
    for dest, (name, flag) in GAIN_FLAGS.items():
        p.add_argument(
            flag,
            dest=dest,
            metavar="V[,V...]",
            help=f"gain {name}: comma-separated diagonal, one per joint or one for all "
            "(overrides the config; write --K=-1,... for values starting with '-')",
        )
    p.add_argument("--sigma-s", dest="sigma_s", metavar="X", help="σ_S > 0 (default: optimised)")
    for name in ("L0", "L1", "L2"):
        p.add_argument(
            f"--{name}",
            dest=name,
            metavar="X",
            help=f"Condition-3 constant {name} ≥ 0 (default: the config's [bound], else fitted)",
        )
    p.add_argument(
        "--lambda-max-M",
        dest="lambda_max_M",
        metavar="X",
        help="λ_max(M) > 0 over the trajectory (default: the config's [bound], else fitted)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--refit",
        action="store_true",
        help="fit L0, L1, L2 and λ_max(M) even where the config's [bound] table gives them "
        "(options still win)",
    )
    g = p.add_argument_group("Condition-3 fit (used only for inputs that are not given)")
    g.add_argument(
        "--box-e",
        metavar="V[,V...]",
        help="half-widths of the sampled position error e per joint (rad or m; default 5e-3)",
    )
    g.add_argument(
        "--box-edot", metavar="V[,V...]", help="half-widths of ė (rad/s or m/s; default 5e-2)"
    )
    g.add_argument(
        "--box-xi", metavar="V[,V...]", help="half-widths of ξ = ∫e dt (rad s or m s; default 5e-3)"
    )
    g.add_argument("--times", type=int, default=1000, help="instants of the path sampled (1000)")
    g.add_argument("--samples", type=int, default=16, help="states drawn per instant (16)")
    g.add_argument("--seed", type=int, default=0, help="seed of the sampled states (0)")
    g.add_argument(
        "--n-sigma",
        type=float,
        default=3.0,
        help="white torque noise enters as n_sigma·‖std‖ (3)",
    )
    g.add_argument(
        "--include-periodic",
        action="store_true",
        help="count the T-periodic torque in d (it is learnable, so by default it is not)",
    )
    g.add_argument(
        "--lambda-max-over",
        choices=["trajectory", "tube", "workspace"],
        default="trajectory",
        help="where λ_max(M) is taken: q_d(t), q_d(t) + sampled e, or --workspace-lo/hi",
    )
    g.add_argument("--workspace-lo", metavar="V[,V...]", help="joint-space box, lower corner")
    g.add_argument("--workspace-hi", metavar="V[,V...]", help="joint-space box, upper corner")
    p.add_argument(
        "--objective",
        choices=["bound", "rate"],
        default="bound",
        help="what σ_S (and c) are chosen for: the smallest bound (default) or the largest γ",
    )


# --- parsing ----------------------------------------------------------------------------------


def _number(text: str, flag: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ConfigError(f"{flag} = {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ConfigError(f"{flag} = {text!r} must be finite")
    return v


def parse_list(text: str, flag: str, n: int, names=None) -> np.ndarray:
    """'1,2,3' (or one value for all joints) -> (n,) float64; ``ConfigError`` naming the flag."""
    parts = [x.strip() for x in str(text).split(",")]
    if any(x == "" for x in parts):
        raise ConfigError(f"{flag} = {text!r} has an empty entry; give comma-separated numbers")
    vals = np.array([_number(x, flag) for x in parts], dtype=np.float64)
    if vals.size == 1:
        vals = np.full(n, vals[0])
    if vals.size != n:
        joints = f" ({', '.join(names)})" if names else ""
        raise ConfigError(
            f"{flag} has {len(parts)} entries; the plant has {n} joints{joints}: "
            f"give {n} values or one for all"
        )
    return vals


def _gain(text, flag, n, names) -> np.ndarray:
    vals = parse_list(text, flag, n, names)
    if np.any(vals <= 0):
        raise ConfigError(f"{flag} = {text!r}: every entry must be > 0")
    return vals


def _nonneg(text, flag) -> float:
    v = _number(text, flag)
    if v < 0:
        raise ConfigError(f"{flag} = {text!r} must be ≥ 0")
    return v


def _positive(text, flag) -> float:
    v = _number(text, flag)
    if v <= 0:
        raise ConfigError(f"{flag} = {text!r} must be > 0")
    return v


# --- the command ------------------------------------------------------------------------------


def compute(args) -> dict:
    """Everything ``run`` prints, as a JSON-able dict (see the module docstring)."""
    import jax

    from smrlc_jax import bound_inputs as bi
    from smrlc_jax import condition3 as c3
    from smrlc_jax import config, theorem
    from smrlc_jax import trajectory as traj

    cfg = config.load(args.config)
    exp = cfg.experiment
    plant = exp.plant
    n, names = plant.n_dof, plant.joint_names
    gains = cfg.gains
    gain_source = {}
    for dest, (name, flag) in GAIN_FLAGS.items():
        text = getattr(args, dest, None)
        if text is None:
            gain_source[name] = "config"
            continue
        gains = gains._replace(**{name: _gain(text, flag, n, names)})
        gain_source[name] = "given"
    given = {}
    for name in ("L0", "L1", "L2"):
        if getattr(args, name, None) is not None:
            given[name] = _nonneg(getattr(args, name), f"--{name}")
    lam_given = None
    if getattr(args, "lambda_max_M", None) is not None:
        lam_given = _positive(args.lambda_max_M, "--lambda-max-M")
    sigma_s = None
    if getattr(args, "sigma_s", None) is not None:
        sigma_s = _positive(args.sigma_s, "--sigma-s")
    # options first, then the config's [bound] table (smrlc tune writes one), then the fit
    consts = {k: bi.Constant(v, "given", "option") for k, v in given.items()}
    if lam_given is not None:
        consts["lambda_max_M"] = bi.Constant(lam_given, "given", "option")
    table = {} if getattr(args, "refit", False) else cfg.resolved.get("bound", {})
    for k, c in bi.from_table(table, f"{cfg.name} [bound]").items():
        if c.source == "fitted":  # when the table was written (smrlc tune: at its initial gains)
            c = bi.Constant(c.value, c.source, f"{c.detail}, fitted when written; --refit: anew")
        consts.setdefault(k, c)
    sigma_from_table = sigma_s is None and "sigma_s" in table
    if sigma_from_table:
        sigma_s = table["sigma_s"]
    given = {k: consts[k].value for k in ("L0", "L1", "L2") if k in consts}
    lam_given = consts["lambda_max_M"].value if "lambda_max_M" in consts else None
    for flag, v in (("--times", args.times), ("--samples", args.samples)):
        if v < 1:
            raise ConfigError(f"{flag} = {v} must be ≥ 1")
    if not (math.isfinite(args.n_sigma) and args.n_sigma >= 0):
        raise ConfigError(f"--n-sigma = {args.n_sigma} must be finite and ≥ 0")

    workspace = None
    if args.lambda_max_over == "workspace" and lam_given is None:
        if args.workspace_lo is None or args.workspace_hi is None:
            raise ConfigError("--lambda-max-over workspace needs --workspace-lo and --workspace-hi")
        workspace = (
            parse_list(args.workspace_lo, "--workspace-lo", n, names),
            parse_list(args.workspace_hi, "--workspace-hi", n, names),
        )
    fit = None
    lam_fit = lam_over = None
    if len(given) == 3 and lam_given is None and args.lambda_max_over != "tube":
        # only λ_max(M) is missing: no states to sample
        if workspace is None:
            ref = traj.reference(exp.path, plant, exp.dt)
            lam_fit = c3.lambda_max_M_trajectory(plant, cfg.plant_params, ref)
        else:
            pts = c3.workspace_points(*workspace)
            lam_fit = c3.lambda_max_M_points(plant, cfg.plant_params, pts)
        lam_over = args.lambda_max_over
    elif len(given) < 3 or lam_given is None:
        half = {}
        for k in ("e", "edot", "xi"):
            text = getattr(args, f"box_{k}")
            if text is None:
                continue
            half[k] = parse_list(text, f"--box-{k}", n, names)
            if np.any(half[k] < 0):
                raise ConfigError(f"--box-{k} = {text!r}: every entry must be ≥ 0")
        box = c3.Box(**{k: tuple(v) for k, v in half.items()})
        fit = c3.fit_config(
            cfg,
            gains=gains,
            box=box,
            sampling=c3.Sampling(n_times=args.times, per_time=args.samples, seed=args.seed),
            n_sigma=args.n_sigma,
            include_periodic=args.include_periodic,
            lambda_over=args.lambda_max_over,
            workspace=workspace,
            fixed=given if len(given) < 3 else None,
        )
        lam_fit, lam_over = fit.lambda_max_M, fit.lambda_over
    for k in ("L0", "L1", "L2"):
        if k not in consts:
            consts[k] = bi.Constant(getattr(fit, k), "fitted", "Condition-3 fit on the box")
    if "lambda_max_M" not in consts:
        consts["lambda_max_M"] = bi.Constant(lam_fit, "fitted", f"over the {lam_over}")
    report = bi.evaluate(
        gains,
        consts,
        reaching=exp.reaching,
        joint_units=plant.joint_units,
        convention=args.convention,
        objective=args.objective,
        sigma_s=sigma_s,
    )
    with jax.enable_x64(True):
        g64 = type(gains)(*(np.asarray(x, np.float64) for x in gains))
        pole = np.asarray(theorem.slow_sliding_pole(g64), np.float64)
    R_eigs = np.linalg.eigvalsh(np.asarray(report["R"], np.float64))

    # with no valid point on the grid, the "optimiser" is only the grid's first point
    opt = "optimised" if report["valid"] else "not optimised: no value gives a bound"
    sigma_src = "config [bound]" if sigma_from_table else "given"
    report["inputs"] = {
        **report["inputs"],
        "sigma_s": {
            "value": report["sigma_s"],
            "source": sigma_src if sigma_s is not None else opt,
        },
        **{
            name: {"value": np.asarray(getattr(gains, name), np.float64).tolist(), "source": s}
            for name, s in gain_source.items()
        },
    }
    if exp.reaching == "boundary":
        report["inputs"]["delta"] = {
            "value": np.asarray(gains.delta, np.float64).tolist(),
            "source": "config",
        }
    if args.convention == "sound":
        report["inputs"]["c"] = {"value": report["c"], "source": opt}
    report["fitted"] = [
        k for k in bi.CONSTANTS if k not in given and (k != "lambda_max_M" or lam_given is None)
    ]
    report["fit"] = fit.as_dict() if fit is not None else None
    report["R_eigenvalues"] = R_eigs.tolist()
    report["objective"] = args.objective
    report["slow_pole"] = pole.tolist()
    report["config"] = {
        "name": cfg.name,
        "plant": plant.name,
        "joint_names": list(names),
        "joint_units": list(plant.joint_units),
        "trajectory": cfg.resolved["trajectory"]["kind"],
        "reaching": exp.reaching,
        "disturbance": cfg.resolved.get("disturbance"),
    }
    box_check = None
    if fit is not None and any(k in report["fitted"] for k in ("L0", "L1", "L2")):
        e_min = float(min(fit.box["e"]))
        ub = report["ultimate_bound"]
        box_check = {
            "box_e_min": e_min,
            "bound_inside_box": None if ub is None else bool(ub <= e_min),
            "meaning": "the fitted envelope holds on the box only; the theorem's conclusion is "
            "self-consistent only when the ball ‖e‖ ≤ ultimate_bound lies inside it",
        }
    report["box_check"] = box_check
    from smrlc_jax.sampled import sampled_loop

    report["sampled_loop"] = sampled_loop(exp, gains, cfg.plant_params, cfg.nominal_params).report()
    return report


def _fmt(x, digits=4) -> str:
    if x is None:
        return "none"
    if isinstance(x, list):
        return "[" + ", ".join(_fmt(v, digits) for v in x) + "]"
    return f"{x:.{digits}g}"


def format_human(rep: dict) -> str:
    from smrlc_jax import bound_inputs

    cf = rep["config"]
    inp = rep["inputs"]
    lines = [
        f"theorem bound (Sec. 2.3), convention {rep['convention']!r}: config {cf['name']!r}, "
        f"plant {cf['plant']!r} ({', '.join(cf['joint_names'])}), {cf['trajectory']}",
        "gains:  "
        + "  ".join(
            f"{k} = {_fmt(inp[k]['value'])} ({inp[k]['source']})"
            for k in ("Lambda", "Gamma", "K", "Q")
        ),
    ]
    lines.append("inputs: " + bound_inputs.describe_inputs(rep))
    lines.append(
        f"        σ_S = {_fmt(inp['sigma_s']['value'])} ({inp['sigma_s']['source']})"
        + (f"  c = {_fmt(inp['c']['value'])} ({inp['c']['source']})" if "c" in inp else "")
        + f"  layer offset Σ q_i δ_i = {_fmt(inp['layer_offset']['value'])} "
        f"({inp['layer_offset']['source']})"
    )
    fit = rep["fit"]
    if fit is not None:
        dist = fit["L0_disturbance"]
        lines.append(
            f"fitted: {', '.join(rep['fitted'])} from the plant and disturbance model on "
            f"{fit['n_samples']} states around the path with |e| ≤ {_fmt(fit['box']['e'], 3)}, "
            f"|ė| ≤ {_fmt(fit['box']['edot'], 3)}, |ξ| ≤ {_fmt(fit['box']['xi'], 3)} "
            f"({fit['method']}); max ‖d_state‖ = {_fmt(fit['max_d_state'])}, "
            f"d_ext worst case = {_fmt(dist['total'])} (steps {_fmt(dist['steps'])}, "
            f"noise {_fmt(dist['noise'])}, periodic {_fmt(dist['periodic'])})"
        )
    R = rep["R"]
    lines.append("R = " + "\n    ".join(_fmt(row) for row in R))
    pd = "yes" if rep["R_positive_definite"] else "no"
    lines.append(f"R positive definite: {pd} (eigenvalues {_fmt(rep['R_eigenvalues'])})")
    lines.append(
        f"σ_d = {_fmt(rep['sigma_d'])}  σ_τ = {_fmt(rep['sigma_tau'])}  "
        f"σ_β = {_fmt(rep['sigma_beta'])}  γ = {_fmt(rep['gamma'])} 1/s  "
        f"ε = {_fmt(rep['epsilon'])}" + (f"  ρ = {_fmt(rep['rho'])}" if "rho" in rep else "")
    )
    if rep["ultimate_bound"] is None:
        lines.append(
            "The theorem gives no bound for these gains: R is not positive definite "
            "(γ = 0, no ultimate bound)."
        )
        if R[0][0] <= 0:
            lines.append(
                f"  (R(1,1) = λ_min(K)/2 − L1 = {_fmt(R[0][0])} ≤ 0 (λ_min(K) − L1 when "
                "L0 ≤ λ_min(Q), except for 'paper'), whatever σ_S and c)"
            )
    else:
        lines.append(f"ultimate bound: limsup ‖e‖ ≤ {bound_inputs.format_bound(rep)}")
        bc = rep["box_check"]
        if bc is not None and not bc["bound_inside_box"]:
            lines.append(
                f"caution: the bound exceeds the fitted box (|e_i| ≤ {_fmt(bc['box_e_min'])}): "
                "Condition 3 was checked only inside it, so the bound is not self-consistent"
            )
    slow = min(abs(p) for p in rep["slow_pole"])
    lines.append(
        f"slowest sliding pole: −{_fmt(slow)} 1/s, so no valid γ can exceed {_fmt(slow)} 1/s"
        + (
            f" (the γ here, {_fmt(rep['gamma'])}, exceeds it: the printed proof is wrong there)"
            if rep["gamma"] > slow
            else ""
        )
    )
    lines.append(f"note: {rep['note']}")
    lines.append(format_sampled(rep["sampled_loop"], rep["ultimate_bound"] is not None))
    return "\n".join(lines)


def format_sampled(sl: dict, has_bound: bool) -> str:
    """The sampled loop's verdict in words (``smrlc_jax.sampled``)."""
    rho = sl["spectral_radius"]
    log10 = sl["log10_spectral_radius"]
    rho_txt = f"{rho:.4g}" if rho is not None else ("∞" if log10 is None else f"10^{log10:.4g}")
    where = (
        f"sampled loop at Δt = {sl['dt'] * 1e3:g} ms (as simulated: substeps, integrator, delay, "
        f"torque limit; linearised along the reference, learning frozen at its target): "
        f"spectral radius of the period map {rho_txt}"
    )
    if sl["stable"]:
        return where + " < 1, stable"
    return (
        where
        + " ≥ 1, UNSTABLE: the loop as sampled diverges from the reference at these gains"
        + (", so the continuous-time bound above does not apply at this Δt" if has_bound else "")
        + " (lower K, Λ or Q/δ, or sample faster)"
    )


def run(args) -> int:
    rep = compute(args)
    if args.json:
        print(json.dumps(rep, indent=2, allow_nan=False))
    else:
        print(format_human(rep))
    return 0
