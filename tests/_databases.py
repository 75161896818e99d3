"""Synthetic transition databases shared by the transition and graph tests."""

import numpy as np

import jaxmotion
from jaxmotion._transitions import window_layout


def database_from_fields(point_cloud, linear, angular, frames, window):
    """A `TransitionDatabase` over clips of `frames` frames, with the given distance fields and no alignment."""
    clip, start, _ = window_layout(frames, window)
    zeros = np.zeros(point_cloud.shape)
    return jaxmotion.TransitionDatabase(
        point_cloud=point_cloud,
        linear=linear,
        angular=angular,
        alignment=jaxmotion.Alignment(zeros, zeros, zeros),
        clip=clip,
        start=start,
        clip_frames=frames,
        window=window,
    )
