"""Numerical core: pure numpy, no I/O, no clocks. Used by services, never uses them."""
