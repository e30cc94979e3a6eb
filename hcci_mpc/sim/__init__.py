"""Plants, closed loops, closed-loop metrics and figures, closed-loop QP test sets."""
