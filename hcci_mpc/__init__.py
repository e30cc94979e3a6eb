"""hcci-mpc: a bench for MPC of a gasoline HCCI engine (virtual engine, ELM, QP solvers)."""

__version__ = "0.1.0"
