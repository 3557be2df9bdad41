"""Visual odometry from a simulated downward camera: floor textures, camera, LK pipeline, backend.

See :mod:`perception.vo.camera` for the image axes and scale, :mod:`perception.vo.pipeline` for
the numerics and :mod:`perception.vo.backend` for the tuner's :class:`VOBackend`.
"""
