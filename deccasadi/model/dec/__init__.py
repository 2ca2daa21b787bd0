"""The DEC controller of Fig. 4, block by block.

``sensors``    Appendix A.A: vestibular, visual, hip and ankle proprioception
``fusion``     Section II.B.2 / Fig. 5: Fusion 1 (angles) and Fusion 2 (velocities)
``estimates``  Appendix A.B: the seven disturbance estimates from unmodified signals
``modules``    Section II.B.3 and A.C: conversion boxes (gain, threshold, filter),
               hip and ankle PD modules
``closedloop`` assembles sensors → fusion → estimates → modules → delays → plant
               into one fixed-step CasADi Function
"""
from .closedloop import Model, ModelSpec, build_model, INPUTS, OUTPUTS

__all__ = ["Model", "ModelSpec", "build_model", "INPUTS", "OUTPUTS"]
