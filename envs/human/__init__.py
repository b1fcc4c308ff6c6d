"""The scripted simulated human (SPEC 8): generic intervention logic + per-task experts."""
from envs.human.core import Expert, Human, HumanParams, HumanState, HumanStep

__all__ = ["Expert", "Human", "HumanParams", "HumanState", "HumanStep"]
