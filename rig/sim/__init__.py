"""The simulated bench: a stand and a probe that speak the real protocols (a product
feature for dry runs and demos; the tests use it too)."""
