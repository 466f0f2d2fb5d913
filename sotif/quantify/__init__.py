"""The paper's own contribution, as pure functions over arrays: the value types, NMS that keeps
every class vector, BSAS-excl merging (Algorithm 1, eq 2), SOTIF entropy, the partial-detection
penalty and the uncertainty level (eqs 3-5). No I/O, no model runtime."""
