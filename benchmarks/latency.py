"""Benchmark section ``latency``: controller step latency (p50, p99 after warm-up), split into network and QP
(``CoNNController.last_timing``), for every QP backend, on paper_1d, cartpole and attitude;
where conn.lam0's time goes; the exported C controller.
"""

from __future__ import annotations

import warnings

import numpy as np

import octoolbox as ot

from .common import Context, box_states, hidden_name, loop_time, network_flops, pct, qp_backends, step_latency, us


def run(ctx: Context):
    s, floor = ctx.s, ctx.floor()
    rows, notes = [], []
    ctx.results["latency"] = {}
    for name in ("paper_1d", "cartpole", "attitude"):
        model = ctx.model(name)
        problem = ot.load_problem(name, constrained=True)
        states = box_states(model, s.steps + s.warmup, seed=1)
        flops = network_flops(model)
        bounds = f"|u| <= {problem.u_max[0]:g}"
        for qp in qp_backends():
            label = f"CoNN + {qp}" if qp in ("clip", "exact", "osqp") else f"CoNN + {qp} (qpsolvers)"
            try:
                controller = ot.CoNNController(model, problem, qp=qp)
            except ot.UnsupportedProblemError:
                rows.append([name, bounds, label, "n/a", "", "", "", "", "", "", "", "non-diagonal R with bounds: not the argmin"])
                continue
            ext = getattr(controller.qp, "_ext", None) if qp == "osqp" else None
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                total, net, qpt, own = step_latency(controller, states, s.warmup, ext)
            net_floor = flops / floor["gemm_flops"] + floor["casadi_buffer"]
            qp_floor = floor["casadi_buffer"] + (pct(own, 50) if own is not None else 0.0)
            step_floor = net_floor + qp_floor + floor["empty_call"]
            rows.append([name, bounds, label, us(pct(total, 50)), us(pct(total, 99)), us(pct(net, 50)), us(pct(qpt, 50)),
                         us(pct(net, 99)), us(pct(qpt, 99)), us(step_floor), f"{pct(total, 50) / step_floor:.0f}x",
                         f"OSQP run_time p50 {us(pct(own, 50))}" if own is not None else ""])
            ctx.results["latency"][(name, qp)] = {"p50": pct(total, 50), "p99": pct(total, 99), "net50": pct(net, 50),
                                                 "qp50": pct(qpt, 50), "n": len(total)}
        rows.append(compiled_row(ctx, name, model, problem, states, bounds))
        if name == "paper_1d":
            rows += exported_rows(ctx, model, problem, states, bounds)
    notes += [
        f"{s.steps} timed steps per row after {s.warmup} warm-up steps; states uniform in the training box of each "
        f"model (paper_1d: {hidden_name(ctx.model('paper_1d').hidden)} {ctx.model('paper_1d').activation}, trained "
        f"with the reproduce study's settings; cartpole and attitude: the same size, trained on {s.small_num} states "
        "near the target; attitude rather than oscillator_2u, since its data takes seconds).",
        "network = CoNNController.last_network_time (conn.lam0); QP = the rest of the call (state check, q, the "
        "box QP); step = perf_counter around the whole call.",
        "floor = the network's flops at the measured GEMM throughput + one CasADi buffer call for the network "
        "and one for q + one Python call (+ OSQP's own run_time, read from its info after every step, for OSQP; "
        "the qpsolvers backends' own solve times are not exposed and not in their floor); x floor = p50 / floor.",
        "The exported rows (octoolbox.export: network, q and the clip as one CasADi Function compiled to C, "
        "where a C compiler exists) show what the step costs compiled: through ctypes from Python, and in C alone.",
    ]
    ctx.table("latency", "controller step latency, microseconds",
              ["problem", "bounds", "controller", "p50 step", "p99 step", "p50 network", "p50 QP", "p99 network",
               "p99 QP", "floor", "x floor", "notes"], rows, notes)
    network_breakdown(ctx, ctx.model("paper_1d"))
    res = ctx.results["latency"]
    clip, osqp = res.get(("paper_1d", "clip")), res.get(("paper_1d", "osqp"))
    if clip:
        ctx.target("CoNN + clip step p50, paper_1d", f"{us(clip['p50'])} us", "<= 20 us", clip["p50"] <= 20e-6)
        ctx.target("CoNN + clip step p99, paper_1d", f"{us(clip['p99'])} us", "<= 60 us", clip["p99"] <= 60e-6)
    if osqp:
        ctx.target("CoNN + OSQP step p50, paper_1d", f"{us(osqp['p50'])} us", "<= 40 us", osqp["p50"] <= 40e-6)
        ctx.target("CoNN + OSQP step p50, paper_1d (higher-dimensions issue)", f"{us(osqp['p50'])} us", "<= 8 us",
                   osqp["p50"] <= 8e-6)
    exact, compiled = res.get(("paper_1d", "exact")), res.get(("paper_1d", "compiled"))
    if exact:
        ctx.target("CoNN + exact box QP step p50, paper_1d", f"{us(exact['p50'])} us", "<= 8 us", exact["p50"] <= 8e-6)
    if compiled:
        ctx.target("CoNNController(compiled=True) step p50 from Python, paper_1d", f"{us(compiled['p50'])} us",
                   "<= 4 us", compiled["p50"] <= 4e-6)


def compiled_row(ctx, name, model, problem, states, bounds):
    """The ``compiled=True`` switch: the whole step as generated C, called by CoNNController."""
    label = "CoNNController(qp='exact', compiled=True)"
    try:
        controller = ot.CoNNController(model, problem, qp="exact", compiled=True, compile_dir=ctx.cache / f"c_{name}")
    except (RuntimeError, OSError) as exc:  # no C compiler
        return [name, bounds, label, "n/a", "", "", "", "", "", "", "", f"not built: {str(exc).splitlines()[0][:60]}"]
    total, _, _, _ = step_latency(controller, states, ctx.s.warmup)
    ctx.results["latency"][(name, "compiled")] = {"p50": pct(total, 50), "p99": pct(total, 99), "n": len(total)}
    return [name, bounds, label, us(pct(total, 50)), us(pct(total, 99)), "", "", "", "", "", "",
            "network, q and the exact box QP in one C call (ctypes)"]


def network_breakdown(ctx, model):
    """Where conn.lam0's time goes: the whole call, its CasADi Function alone, its parts, and
    the same Function compiled to machine code (CasADi's JIT with the system C compiler)."""
    import casadi as ca

    calls = 20_000 if not ctx.s.quick else 2_000
    x = np.array(model.x_high.numpy() * 0.3)
    rows, parts = [], {}

    def buffered(fun, n_in):
        buf, trigger = fun.buffer()
        args = [np.full(fun.size1_in(i), 0.3) for i in range(n_in)]
        outs = [np.zeros(fun.size1_out(i)) for i in range(fun.n_out())]
        for i, a in enumerate(args):
            buf.set_arg(i, memoryview(a))
        for i, o in enumerate(outs):
            buf.set_res(i, memoryview(o))
        return trigger, (buf, args, outs)

    model.lam0(x)
    parts["lam0"] = loop_time(lambda: model.lam0(x), calls)
    rows.append(["conn.lam0(x): the whole call", us(parts["lam0"]), "copy x in, one CasADi call, copy lam0 out"])
    fun = getattr(model._deployed, "function", None)
    if fun is not None:
        trigger, keep = buffered(fun, 1)
        parts["vm"] = loop_time(trigger, calls)
        rows.append(["its CasADi MX Function alone (Function.buffer())", us(parts["vm"]),
                     f"{fun.n_instructions()} virtual-machine instructions"])
        Ws = list(model.deployed().head(1).weights)
        W = max(Ws, key=lambda w: w.size)
        h = ca.MX.sym("h", W.shape[1])
        trigger_mv, keep_mv = buffered(ca.Function("mv", [h], [ca.mtimes(ca.DM(W), h)]), 1)
        parts["matvec"], parts["matvec_size"] = loop_time(trigger_mv, calls), W.size
        rows.append([f"  its largest matrix-vector product ({W.shape[0]}x{W.shape[1]})", us(parts["matvec"]),
                     f"{W.size} multiply-adds, {parts['matvec'] / W.size * 1e9:.2f} ns each"])
        units = sum(model.hidden)
        a = ca.MX.sym("a", units)
        act = ca.if_else(a > 20.0, a, ca.log1p(ca.exp(ca.fmin(a, 20.0))))
        trigger_act, keep_act = buffered(ca.Function("act", [a], [act]), 1)
        parts["act"], parts["units"] = loop_time(trigger_act, calls), units
        rows.append([f"  its {units} softplus evaluations", us(parts["act"]), "scalar exp and log1p from libm"])
        try:
            xs = ca.MX.sym("x", model.nx)
            jit = ca.Function("conn_lam0_jit", [xs], [fun(xs)],
                              {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O3"], "verbose": False}})
            trigger_jit, keep_jit = buffered(jit, 1)
            parts["jit"] = loop_time(trigger_jit, calls)
            rows.append(["the same Function compiled (CasADi JIT, cc -O3)", us(parts["jit"]),
                         "the arithmetic itself, no interpreter"])
        except Exception as exc:  # no C compiler: say so
            rows.append(["the same Function compiled (CasADi JIT)", "n/a", f"{type(exc).__name__}: {str(exc)[:60]}"])
    ctx.table("latency", "where conn.lam0's time goes (paper_1d network, microseconds per call)",
              ["part", "time", "notes"], rows,
              ["Mean per call over loops of calls; the parts are separate CasADi Functions of the same sizes."])
    ctx.results["network_breakdown"] = parts


def exported_rows(ctx, model, problem, states, bounds):
    """The same controller exported to C (octoolbox.export), if that module and a C compiler exist."""
    try:
        from octoolbox.export import controller_function, generate_c
    except ImportError:
        return []
    try:
        gen = generate_c(controller_function(model, problem, qp="clip"), ctx.cache / "export_paper_1d_clip",
                         harness_box=(model.x_low.numpy(), model.x_high.numpy()))
        exported = gen.load()
        total, *_ = step_latency(exported, states, ctx.s.warmup)
        harness = gen.run_harness(10_000 if ctx.s.quick else 100_000)
    except Exception as exc:  # an optional comparison: report why it is missing
        return [["paper_1d", bounds, "exported C (octoolbox.export)", "n/a", "", "", "", "", "", "", "", f"{type(exc).__name__}: {exc}"[:80]]]
    ctx.results["exported"] = {"python_p50": pct(total, 50), "c_median": harness.median_ns * 1e-9}
    return [
        ["paper_1d", bounds, "exported C via ctypes (octoolbox.export)", us(pct(total, 50)), us(pct(total, 99)),
         "", "", "", "", "", "", "the whole step as one compiled C call"],
        ["paper_1d", bounds, "exported C, in the C harness (no Python)", f"{harness.median_ns / 1e3:.2f}", "",
         "", "", "", "", "", "", f"p90 {harness.p90_ns / 1e3:.2f}; one clock pair ({harness.clock_overhead_ns:.0f} ns) included"],
    ]


def prose(ctx: Context) -> list[str]:
    """Where the time goes in one controller step on paper_1d (this run's numbers)."""
    f = ctx.floor()
    lat = ctx.results.get("latency", {})
    clip, osqp = lat.get(("paper_1d", "clip")), lat.get(("paper_1d", "osqp"))
    model = ctx.models.get("paper_1d")
    out = []
    if clip and model is not None:
        flops = network_flops(model)
        exported = ctx.results.get("exported")
        parts = ctx.results.get("network_breakdown", {})
        text = (f"* CoNN + clip on paper_1d: p50 {us(clip['p50'])} us = network {us(clip['net50'])} us + the rest "
                f"{us(clip['qp50'])} us (state check, q and the clip in one CasADi call, copies). The network's "
                f"{flops} flops would take {flops / f['gemm_flops'] * 1e9:.0f} ns at the BLAS rate, but one state "
                "is a chain of matrix-vector products and scalar transcendentals that no BLAS speeds up.")
        if "vm" in parts:
            text += (f" Of conn.lam0's {us(parts['lam0'])} us, the CasADi Function takes {us(parts['vm'])} us: its "
                     f"largest matrix-vector product {us(parts['matvec'])} us ({parts['matvec'] / parts['matvec_size'] * 1e9:.2f} "
                     f"ns per multiply-add) and its {parts['units']} softplus evaluations {us(parts['act'])} us; the "
                     "rest is the Python call and the copies.")
        if "jit" in parts:
            text += (f" Compiled to machine code (CasADi's JIT, cc -O3) the same Function takes {us(parts['jit'])} us, "
                     f"so CasADi's interpreter adds {parts['vm'] / parts['jit'] - 1:.0%} to the arithmetic.")
        if exported:
            ratio = clip["p50"] / exported["python_p50"]
            text += (f" The whole step generated as C by octoolbox.export takes {exported['c_median'] * 1e6:.2f} us in C "
                     f"(its network unrolled to scalar code) and {us(exported['python_p50'])} us called from Python "
                     "through ctypes; " + (f"the CoNNController step is {ratio:.1f}x that." if ratio >= 1 else
                                            f"the CoNNController step is faster than that ({ratio:.1f}x): from Python, "
                                            "ctypes' per-call cost outweighs what the compiled code saves."))
        out.append(text)
    if osqp:
        binding = f["osqp_call_p50"] - f["osqp_own_p50"]
        out.append(f"* CoNN + OSQP on paper_1d: p50 {us(osqp['p50'])} us, of which the QP side {us(osqp['qp50'])} us. "
                   f"OSQP's own run_time is {us(f['osqp_own_p50'])} us per solve ({f['osqp_iter_p50']:.0f} ADMM "
                   "iterations without termination checks, which identify the active set; the reduced KKT system "
                   "of that set, solved and KKT-checked in Python, makes the answer exact), and OSQPQP.solve takes "
                   f"{us(f['osqp_call_p50'])} us around it: the other {us(binding)} us are OSQP's Python bindings "
                   "(update_data_vec, solve, reading the dual) and the exact finish.")
    return out
