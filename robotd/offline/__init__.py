"""Offline work on recordings: replay, calibration, evaluation against truth."""
