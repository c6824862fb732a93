"""Walls and corners: wall-base reduction of each scan, line fitting with dynamic gates, corners."""
