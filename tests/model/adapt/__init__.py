"""Tests of model.adapt."""
