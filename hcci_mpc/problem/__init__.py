"""The MPC problem as data: configuration, the paper's cases, the condensed QP, its trajectory form and its CasADi expressions."""
