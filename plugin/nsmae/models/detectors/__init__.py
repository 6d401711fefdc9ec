"""Detectors (MODELS): ``embedding`` + BEV ``decoder`` + task ``heads``; see :mod:`nsmae.models.detectors.base`."""

from nsmae.models.detectors.base import VFFSECOND, BEVDet, BEVDetector3D, BEVFusion, CenterPoint

__all__ = ["BEVDetector3D", "BEVFusion", "BEVDet", "CenterPoint", "VFFSECOND"]
