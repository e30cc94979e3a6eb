"""The virtual engine that plays the test bench, and its model-mismatch variants."""
