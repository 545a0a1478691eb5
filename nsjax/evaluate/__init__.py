"""Evaluation of a trained planner on the nuScenes open-loop protocol."""
