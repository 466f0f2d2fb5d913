"""The online self-surveillance loop: tracking, risk aggregation, degradation, logging."""
