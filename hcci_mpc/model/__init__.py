"""The ELM, the identification experiments on the virtual engine, and the identification pipeline."""
