"""Benchmarks behind ``sotif bench``: each module's ``run(...)`` returns a JSON-ready dict."""
