"""The controller as an embedded controller: one self-contained C step per controller (``hcci_step.c``)."""
