"""Evaluation: reconstruction metrics of trained submaps, relocalization errors and recall, reports."""
