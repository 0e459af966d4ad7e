"""Why regionreach_jax carries its own small Tsit5 instead of calling diffrax: measured.

Both integrate the same closed-loop vector field (``controller.closed_loop``) of
``paper-stabilized`` with Tsit5 and a PI(D) controller at rtol 1e-6 (atol 1e-9, the max
norm on both sides) over ``--t-final`` seconds:

* one run: ``diffrax.diffeqsolve`` (saving only the end) against ``integrate.run_segment``
  (the while loop ``simulate`` runs, one save at the end);
* an ensemble of ``--members`` members (K spread over [5, 15]) with per-member steps:
  ``jax.vmap`` of ``diffeqsolve`` (diffrax's way: a batched while loop, the field vmapped,
  member-major) against ``ensemble.run_members`` (member-minor: the field written for a
  trailing member axis, each member with its own step and time in the carry).

Wall times after compile, median of ``--repeats`` interleaved runs, on one host device
(both sides single-program: a per-core comparison).

    pip install diffrax   # not a dependency of the package
    python benchmarks/diffrax_comparison.py [--members 64] [--t-final 10] [--json PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import regionreach_jax as rr
from regionreach_jax import controller, ensemble, integrate


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=64)
    parser.add_argument("--t-final", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    try:
        import diffrax
    except ImportError:
        raise SystemExit("diffrax is not installed: pip install diffrax") from None

    rtol, atol = 1e-6, 1e-9

    def max_norm(tree):  # ours: the max norm (README "Integrators"); diffrax's default is RMS
        return jnp.max(jnp.stack([jnp.max(jnp.abs(leaf)) for leaf in jax.tree.leaves(tree)]))

    scenario = rr.preset("paper-stabilized").replace(
        t_final=args.t_final,
        save_every=int(round(args.t_final / 1e-3)),  # one save: the end (as diffrax saves)
        **{"options.integrator": "tsit5", "options.rtol": rtol, "options.atol": atol},
    )
    cfg, params = scenario.config(), scenario.params()
    field = controller.closed_loop(cfg)
    term = diffrax.ODETerm(lambda t, y, p: field(t, y, p)[0])

    def diffrax_solve(p):
        sol = diffrax.diffeqsolve(
            term,
            diffrax.Tsit5(),
            0.0,
            args.t_final,
            1e-3,
            controller.initial_state(p),
            args=p,
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, norm=max_norm),
            max_steps=1_000_000,
        )
        return sol.ys, sol.stats["num_accepted_steps"]

    gains = np.linspace(5.0, 15.0, args.members)

    def with_gain(p, k):
        return dataclasses.replace(p, K=jnp.stack([k, k]))

    single_diffrax = jax.jit(diffrax_solve)
    blocks = integrate.num_blocks(cfg)

    def ours(p):  # the forward path simulate uses (a while loop; solve's bounded scan is for gradients)
        carry = integrate.run_segment(p, integrate.start(p, cfg=cfg), cfg=cfg, blocks=blocks, save=False)[0]
        return carry

    single_ours = jax.jit(ours)
    ensemble_diffrax = jax.jit(jax.vmap(lambda k: diffrax_solve(with_gain(params, k))))
    member_params = ensemble.stack_members(
        [scenario.replace(**{"gains.K": [float(k)] * 2}).params() for k in gains]
    )

    cases = {
        "single: diffrax Tsit5 + PIDController": lambda: jax.block_until_ready(single_diffrax(params)),
        "single: integrate.run_segment (tsit5)": lambda: jax.block_until_ready(single_ours(params)),
        f"ensemble of {args.members}: vmap(diffeqsolve)": lambda: jax.block_until_ready(
            ensemble_diffrax(jnp.asarray(gains))
        ),
        f"ensemble of {args.members}: ensemble.run_members": lambda: ensemble.run_members(cfg, member_params),
    }
    for run in cases.values():  # compile
        run()
    times = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, run in cases.items():
            t0 = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - t0)
    ys, steps = single_diffrax(params)
    ours = single_ours(params)
    gap = max(
        float(jnp.max(jnp.abs(getattr(ys, k)[-1] - getattr(ours.state, k)))) for k in controller.STATE_FIELDS
    )
    rows = [
        {"case": name, "wall_s": statistics.median(t), "wall_s_min": min(t), "wall_s_max": max(t)}
        for name, t in times.items()
    ]
    print(f"paper-stabilized, {args.t_final:g} s, tsit5 rtol {rtol:g}; {len(jax.devices())} host devices")
    print(
        f"accepted steps: diffrax {int(steps)}, ours {int(ours.monitors.steps_done)}; "
        f"final-state gap {gap:.2e}"
    )
    for r in rows:
        print(f"  {r['case']:>45}: {r['wall_s']:.3f} s [{r['wall_s_min']:.3f}-{r['wall_s_max']:.3f}]")
    out = {
        "rows": rows,
        "diffrax_steps": int(steps),
        "our_steps": int(ours.monitors.steps_done),
        "final_state_gap": gap,
        "diffrax_version": diffrax.__version__,
        "note": "both use the max norm over state entries (diffrax's default is RMS)",
    }
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
