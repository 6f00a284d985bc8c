"""Thin command-line entry points (tyro); the logic lives in the packages they call."""
