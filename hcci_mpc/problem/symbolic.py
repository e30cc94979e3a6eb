"""The controllers' QP data as CasADi SX functions, for code generation (:mod:`hcci_mpc.codegen`).

The arithmetic is not repeated here: the condensing, the QP's rows and cost, the NLP's cost and rows and the
hard-bound check are the functions of :mod:`hcci_mpc.problem.assembly` run on SX (the numpy path runs the same
functions on arrays), the observer's correction is :func:`hcci_mpc.control.estimation.innovation_update`, and
the data they combine are the builder's (:class:`hcci_mpc.problem.condense.QPBuilder`) and
:class:`hcci_mpc.problem.config.HardBounds`. What is here is each generated function's inputs and outputs;
``tests/test_compiled.py`` proves the two executions agree to round-off.

* ``paper_qp_{hard,soft}(z, u_prev, R, d2, margin) -> (P, Gt, q, h, const)``: the paper's QP,
  linearized at (z, u_prev) (:class:`hcci_mpc.problem.condense.LinearizedQP`);
* ``ltv_lin(x_bar0, U_bar, u_prev) -> (free0, Phi, Su)``: the preparation of :class:`hcci_mpc.problem.trajectory.TrajectoryQP`;
* ``ltv_mat_{hard,soft}(Su) -> (P, Gt)`` and ``ltv_vec_{hard,soft}(x0, x_bar0, free0, Phi, Su, u_prev, R, d2,
  margin) -> (q, h, const)``: the feedback phase;
* ``sqp_qp_{hard,soft}(z, u_prev, x, R, d2, margin) -> (P, Gt, q, h, const, J, g, grad, viol, g_max, ok)``: the
  QP along the rollout of the moves ``x`` and J_NL and the nonlinear rows there (one SQP trial point);
* ``verify_{hard,soft}``, ``observer``, ``elm_f``: the solution check, the observer update, one model step.

``Gt`` is G transposed (n x m): its column-major data are G's rows, the layout DAQP reads. ``R`` is the
(Ny, p) reference window stage by stage, ``U_bar`` the (Ny, m) inputs stage by stage. Without an
output-disturbance model, ``d2`` and ``margin`` are ignored (pass zeros).
"""

from __future__ import annotations

import math
from typing import Any

from hcci_mpc.problem.assembly import (
    CASADI,
    CASADI_MX,
    hard_violation,
    lti_responses,
    nonlinear_cost_rows,
    qp_matrices,
    qp_vectors,
    trajectory_responses,
)
from hcci_mpc.problem.condense import QPBuilder
from hcci_mpc.problem.config import HardBounds, MPCConfig
from hcci_mpc.problem.trajectory import TrajectoryQP


def _ca() -> Any:
    import casadi as ca

    return ca


class SymbolicQP:
    """SX expressions of the QP pieces for one (model, configuration)."""

    def __init__(self, model: Any, config: MPCConfig, symbols: str = "SX") -> None:
        ca = _ca()
        self._X = getattr(ca, symbols)  # SX: straight-line code; MX: calls to the model's function and matrix loops
        self.ops = CASADI_MX if symbols == "MX" else CASADI
        self.model, self.config = model, config
        self.traj = TrajectoryQP(model, config)
        self.n, self.m, self.p = model.n_outputs_, model.n_inputs_, len(config.tracked)
        self.f, _ = model.to_casadi()
        z, u = ca.SX.sym("z", self.n), ca.SX.sym("u", self.m)
        zn = self.f(z, u)
        self.lin = ca.Function("elm_lin", [z, u], [zn, ca.jacobian(zn, z), ca.jacobian(zn, u)])
        self.offset = config.disturbance == "output"

    def builder(self, soft: bool) -> QPBuilder:
        return self.traj.builders[soft]

    # ------------------------------------------------------------ pieces
    def assemble_mat(self, b: QPBuilder, Su: Any) -> tuple[Any, Any]:
        """(P, G) from the sensitivities: :func:`hcci_mpc.problem.assembly.qp_matrices` on SX."""
        return qp_matrices(self.ops, b, Su)

    def assemble_vec(self, b: QPBuilder, free: Any, Su: Any, u_prev: Any, R: Any, d2: Any, margin: Any) -> tuple[Any, Any, Any]:
        """(q, h, const) from the free response: :func:`hcci_mpc.problem.assembly.qp_vectors` on SX (the output offset
        and the back-off enter with an output-disturbance model only, as in the numpy twin)."""
        offset = (d2, margin) if self.offset else (None, None)
        return qp_vectors(self.ops, b, free, Su, u_prev, R, *offset)

    def paper_responses(self, z: Any, u_prev: Any) -> tuple[Any, Any]:
        """Free response and sensitivities of the paper's LTI prediction: :func:`hcci_mpc.problem.assembly.lti_responses`
        on SX, at the CasADi ELM's linearization."""
        ca = _ca()
        f0, A, B = self.lin(z, u_prev)
        d1 = f0 - ca.mtimes(A, z) - ca.mtimes(B, u_prev)
        return lti_responses(self.ops, self.traj.builder, A, B, d1, z, u_prev)

    def ltv_responses(self, x_bar0: Any, U_bar: Any, u_prev: Any) -> tuple[Any, Any, Any]:
        """(free0, Phi, Su) along the rollout: :func:`hcci_mpc.problem.assembly.trajectory_responses` on SX, over the
        CasADi ELM's linearizations."""
        m, x, stages = self.m, x_bar0, []
        for j in range(self.config.n_y):
            uj = U_bar[j * m : (j + 1) * m]
            f, A, B = self.lin(x, uj)
            stages.append((f, A, B, uj))
            x = f
        return trajectory_responses(self.ops, self.traj.builder, self.traj.cum, stages, u_prev, self.n)

    def inputs(self, u_prev: Any, x: Any) -> Any:
        """The inputs over the horizon (stage by stage) of the moves in x."""
        ca = _ca()
        return ca.vertcat(*[u_prev + ca.mtimes(ca.DM(self.traj.cum[j]), x[: self.traj.n_du]) for j in range(self.config.n_y)])

    # ------------------------------------------------------------ functions
    def _sym(self) -> dict[str, Any]:
        c = self.config
        n, m = self.n, self.m
        return {
            "z": self._X.sym("z", n),
            "u_prev": self._X.sym("u_prev", m),
            "R": self._X.sym("R", c.n_y * self.p),
            "d2": self._X.sym("d2", n),
            "margin": self._X.sym("margin", n),
        }

    def _dense(self, name: str, ins: list[Any], outs: list[Any], in_names: list[str], out_names: list[str]) -> Any:
        ca = _ca()
        return ca.Function(name, ins, [ca.densify(o) for o in outs], in_names, out_names, {"cse": True})

    def paper_qp(self, soft: bool) -> Any:
        s, b = self._sym(), self.builder(soft)
        free, Su = self.paper_responses(s["z"], s["u_prev"])
        P, G = self.assemble_mat(b, Su)
        q, h, const = self.assemble_vec(b, free, Su, s["u_prev"], s["R"], s["d2"], s["margin"])
        names = ["z", "u_prev", "R", "d2", "margin"]
        return self._dense(
            f"paper_qp_{'soft' if soft else 'hard'}",
            [s[k] for k in names],
            [P, G.T, q, h, const, self._ok(s["z"], s["u_prev"], s["R"])],
            names,
            ["P", "Gt", "q", "h", "const", "ok"],
        )

    def ltv_lin(self) -> Any:
        c = self.config
        x_bar0, U_bar, u_prev = self._X.sym("x_bar0", self.n), self._X.sym("U_bar", c.n_y * self.m), self._X.sym("u_prev", self.m)
        free0, Phi, Su = self.ltv_responses(x_bar0, U_bar, u_prev)
        return self._dense("ltv_lin", [x_bar0, U_bar, u_prev], [free0, Phi, Su], ["x_bar0", "U_bar", "u_prev"], ["free0", "Phi", "Su"])

    def _ltv_shapes(self) -> dict[str, Any]:
        c = self.config
        ns = len(self.traj.builder.signal_index)
        return {
            "x0": self._X.sym("x0", self.n),
            "x_bar0": self._X.sym("x_bar0", self.n),
            "free0": self._X.sym("free0", c.n_y * ns),
            "Phi": self._X.sym("Phi", c.n_y * ns, self.n),
            "Su": self._X.sym("Su", c.n_y * ns, self.traj.n_du),
        }

    def ltv_mat(self, soft: bool) -> Any:
        Su = self._ltv_shapes()["Su"]
        P, G = self.assemble_mat(self.builder(soft), Su)
        return self._dense(f"ltv_mat_{'soft' if soft else 'hard'}", [Su], [P, G.T], ["Su"], ["P", "Gt"])

    def ltv_vec(self, soft: bool) -> Any:
        ca = _ca()
        s, t = self._sym(), self._ltv_shapes()
        free = t["free0"] + ca.mtimes(t["Phi"], t["x0"] - t["x_bar0"])
        q, h, const = self.assemble_vec(self.builder(soft), free, t["Su"], s["u_prev"], s["R"], s["d2"], s["margin"])
        names = ["x0", "x_bar0", "free0", "Phi", "Su"]
        ins = [t[k] for k in names] + [s[k] for k in ("u_prev", "R", "d2", "margin")]
        return self._dense(
            f"ltv_vec_{'soft' if soft else 'hard'}",
            ins,
            [q, h, const, self._ok(t["x0"], s["u_prev"], s["R"])],
            names + ["u_prev", "R", "d2", "margin"],
            ["q", "h", "const", "ok"],
        )

    def sqp_qp(self, soft: bool) -> Any:
        """The QP along the rollout of the moves ``x``, its gradient P x + q there (= J_NL's) and J_NL, g at ``x``
        (so a trial point of the line search, once accepted, has its next QP built already)."""
        ca = _ca()
        s, b = self._sym(), self.builder(soft)
        x = self._X.sym("x", b.n_vars)
        free, _Phi, Su = self.ltv_responses(s["z"], self.inputs(s["u_prev"], x), s["u_prev"])
        P, G = self.assemble_mat(b, Su)
        q, h, const = self.assemble_vec(b, free, Su, s["u_prev"], s["R"], s["d2"], s["margin"])
        J, g = self._nl_expr(s, b, x)
        names = ["z", "u_prev", "x", "R", "d2", "margin"]
        ins = [s["z"], s["u_prev"], x, s["R"], s["d2"], s["margin"]]
        viol = ca.sum1(ca.fmax(g, 0)) if g.numel() else self._X(0)
        g_max = ca.fmax(0, ca.mmax(g)) if g.numel() else self._X(0)
        return self._dense(
            f"sqp_qp_{'soft' if soft else 'hard'}",
            ins,
            [P, G.T, q, h, const, J, g, ca.mtimes(P, x) + q, viol, g_max, self._ok(s["z"], s["u_prev"], s["R"])],
            names,
            ["P", "Gt", "q", "h", "const", "J", "g", "grad", "viol", "g_max", "ok"],
        )

    def _nl_expr(self, s: dict[str, Any], b: QPBuilder, x: Any) -> tuple[Any, Any]:
        """J_NL and the nonlinear rows g(x) <= 0: :func:`hcci_mpc.problem.assembly.nonlinear_cost_rows` on SX, over the
        CasADi ELM's rollout of the moves (as :class:`hcci_mpc.control.sqp.NonlinearRows` over the numpy ELM's)."""
        ca, c = _ca(), self.config
        U, sig, zj, Y = self.inputs(s["u_prev"], x), b.signal_index.tolist(), s["z"], []
        for j in range(c.n_y):
            zj = self.f(zj, U[j * self.m : (j + 1) * self.m])
            Y.append(zj[sig])
        offset = (s["d2"], s["margin"]) if self.offset else (None, None)
        return nonlinear_cost_rows(self.ops, b, ca.vertcat(*Y), s["R"], x, *offset)

    def elm_lin(self) -> Any:
        """One model step and its Jacobians at (z, u): (f, A, B), A and B dense (the C step's loops call it per stage)."""
        z, u = self._X.sym("z", self.n), self._X.sym("u", self.m)
        f, A, B = self.lin(z, u)
        return self._dense("elm_lin", [z, u], [f, A, B], ["z", "u"], ["f", "A", "B"])

    def elm_f(self) -> Any:
        z, u = self._X.sym("z", self.n), self._X.sym("u", self.m)
        return self._dense("elm_f", [z, u], [self.f(z, u)], ["z", "u"], ["z_next"])

    def verify(self, soft: bool) -> Any:
        """Check a solution on the buffers: (QP residual, hard-bound violation, objective, gap, applied u, clip).

        Mirrors the controller's verification (:meth:`hcci_mpc.control.contract.Controller._verified`) and the
        clipping of the first move (``step``)."""
        ca, c, b = _ca(), self.config, self.builder(soft)
        n, m_rows, nd, mm = b.n_vars, b.n_rows, b.n_du, self.m
        x, y, P, Gt = self._X.sym("x", n), self._X.sym("y", m_rows), self._X.sym("P", n, n), self._X.sym("Gt", n, m_rows)
        q, h, const, u_prev = self._X.sym("q", n), self._X.sym("h", m_rows), self._X.sym("const"), self._X.sym("u_prev", mm)
        finite = ca.fabs(ca.sum1(x)) < 1e300  # NaN or inf anywhere in x makes the residual inf (fmax drops NaN)
        res = ca.if_else(finite, ca.fmax(0, ca.mmax(ca.mtimes(Gt.T, x) - h)), ca.inf)
        Px = ca.mtimes(P, x)
        xPx, qx = ca.dot(x, Px), ca.dot(q, x)
        du = x[:nd]
        hard = hard_violation(self.ops, HardBounds.of(c), du, u_prev)
        du0 = x[:mm]
        u = ca.fmin(ca.fmax(u_prev + ca.fmin(ca.fmax(du0, ca.DM(c.du_min)), ca.DM(c.du_max)), ca.DM(c.u_min)), ca.DM(c.u_max))
        clip = ca.mmax(ca.fabs(u - (u_prev + du0)))
        names = ["x", "y", "P", "Gt", "q", "h", "const", "u_prev"]
        return self._dense(
            f"verify_{'soft' if soft else 'hard'}",
            [x, y, P, Gt, q, h, const, u_prev],
            [res, hard, 0.5 * xPx + qx + const, ca.fabs(xPx + qx + ca.dot(h, y)), u, clip],
            names,
            ["residual", "hard", "objective", "gap", "u", "clip"],
        )

    def _ok(self, z: Any, u_prev: Any, R: Any) -> Any:
        ca, c = _ca(), self.config
        s = {"z": z, "u_prev": u_prev, "R": R}
        bounds = HardBounds.of(c)
        from hcci_mpc.control.estimation import GateRule

        rule = GateRule.of(self.model, c)  # z finite and plausible (the measurement gate's range)
        conds = [ca.fabs(s["z"][i]) < 1e300 for i in range(self.n)]
        conds += [s["z"][i] >= float(rule.lo[i]) for i in range(self.n) if math.isfinite(rule.lo[i])]
        conds += [s["z"][i] <= float(rule.hi[i]) for i in range(self.n) if math.isfinite(rule.hi[i])]
        conds += [s["u_prev"][i] >= bounds.u_lo[i] for i in range(self.m)]
        conds += [s["u_prev"][i] <= bounds.u_hi[i] for i in range(self.m)]
        for j in range(c.n_y):
            for i in range(self.p):
                r = s["R"][j * self.p + i]
                conds += [r >= c.y_min[i], r <= c.y_max[i]]
        ok = conds[0]
        for cond in conds[1:]:
            ok = ca.logic_and(ok, cond)
        return ok

    def observer(self) -> Any:
        """One update of the output-disturbance observer behind the measurement gate after its first measurement
        (the arithmetic of :func:`hcci_mpc.control.estimation.gated_update`, on SX) and the back-off margin kappa *
        innovation spread; ``forced`` = 1 when the innovation rejections in a row reached the rule's limit."""
        from hcci_mpc.control.estimation import GateRule, gated_update

        ca, c = _ca(), self.config
        z, u_prev = self._X.sym("z", self.n), self._X.sym("u_prev", self.m)
        x_prev, d_prev, var_prev = self._X.sym("x_prev", self.n), self._X.sym("d_prev", self.n), self._X.sym("var_prev", self.n)
        forced = self._X.sym("forced")
        gains = (c.observer_state_gain, c.observer_disturbance_gain)
        rule = GateRule.of(self.model, c)
        x, d, var, plausible, accepted = gated_update(self.ops, rule, self.f(x_prev, u_prev), z, d_prev, var_prev, gains, forced > 0.5)
        return self._dense(
            "observer",
            [z, u_prev, x_prev, d_prev, var_prev, forced],
            [x, d, var, c.backoff_kappa * ca.sqrt(var), plausible, accepted],
            ["z", "u_prev", "x_prev", "d_prev", "var_prev", "forced"],
            ["x", "d", "var", "margin", "plausible", "accepted"],
        )
