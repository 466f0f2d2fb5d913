"""Scenarios (the sanitation worker, ...) and their closed-loop simulation."""
