"""QP solvers and their adapters for the condensed MPC QP (filled in by the MPC issue)."""
