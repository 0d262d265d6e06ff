"""Tests of bench/ scripts."""
