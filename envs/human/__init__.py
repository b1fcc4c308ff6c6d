"""The scripted simulated human (SPEC 8): generic intervention logic + per-task experts."""
from envs.human.core import HARM_TEST, Expert, Human, HumanParams, HumanState, HumanStep

__all__ = ["HARM_TEST", "Expert", "Human", "HumanParams", "HumanState", "HumanStep"]
