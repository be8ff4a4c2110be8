"""Worked examples from the paper."""
