"""Learned impact predictors (NAE, DPE, OIPP-NAE, OIPP-DPE, ablations, residual); see docs/learning.md."""
