"""Plots and rerun logging: all matplotlib and rerun code of hiball-graph lives here."""
