"""Benchmarks: each writes JSON plus a markdown table (see ``common.write_results``)."""
