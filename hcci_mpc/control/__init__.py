"""The controllers on one contract: linear MPC, NMPC, RTI, SQP, their compiled twins, the observer."""
