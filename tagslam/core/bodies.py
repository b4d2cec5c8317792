"""Bodies other than the map and the rig: moving bodies carrying tags, and a static rig.

TagSLAM's world is made of bodies (Pfrommer & Daniilidis 2019, tagslam_web "input files"): a
body is static (one pose) or dynamic (a pose per frame in which it is seen); tags sit on a body
at ``T_body_tag``, known (a prior) or estimated. tagslam's main graph
(:mod:`tagslam.backends.graph`) holds the map (the static tags) and the rig the cameras are on;
this section adds the others:

* ``bodies.moving``: a dynamic body with tags (a wand, a tumbling block, a board moved about).
  Its tags are not map tags: their observations go to :mod:`tagslam.backends.graph_bodies`,
  which gives the body a pose ``T_world_body`` per frame it is seen in and each of its tags one
  ``T_body_tag`` shared by all frames (a prior where the tag has a ``position``). Between frames
  the body has no motion model unless ``motion_sigma_rot``/``motion_sigma_trans`` are both > 0
  (TagSLAM's ``fake_odom_*_noise``: a zero-motion factor between its consecutive poses), or
  its own odometry (``odometry_topic`` of the run's bag or ``odometry_file``, TagSLAM's
  ``odom_topic``; ``odom_position``/``odom_orientation`` its ``T_body_odom``): the step between
  two consecutive poses, at ``odom_sigma_rot``/``odom_sigma_trans`` per frame, in place of the
  zero-motion factor wherever both frames have odometry.
* ``bodies.amnesia`` (TagSLAM's ``amnesia``): every frame starts again from the priors, as
  TagSLAM's ``copyPosesAndReset`` does; the static poses of the body graph (the tags on their
  bodies, a static rig and its cameras) are copies per frame, each with its prior, so that a
  frame's body poses rest on that frame's observations alone (and the fake odometry).
* ``bodies.joint``: with a moving rig (no amnesia, ``backend.factor_model: corners``), the
  last solve is one: the map's corner refinement and the body graph together, the rig's poses,
  the map's tags and the calibrated extrinsics shared (:mod:`tagslam.backends.graph_joint`;
  on by default); off, the body graph holds the rig and the extrinsics at the backend's
  estimate.
* ``bodies.static_rig``: the cameras are on a static body (TagSLAM's ``rig_body`` with
  ``is_static``): the rig has one pose ``T_world_rig`` (``rig_position``, ``rig_orientation``,
  a prior of ``rig_sigma_rot``/``rig_sigma_trans``), every frame's; the cameras of
  ``calibration.cameras`` with a prior are variables of the body graph, tied to it.

Checked by :func:`check_bodies`; tests/test_graph_bodies.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tagslam.core.errors import ConfigError


@dataclass
class KnownTag:
    """A tag's pose in a frame, with a prior of ``sigma_rot`` (rad) / ``sigma_trans`` (m):
    ``T_world_tag`` of ``tags.known`` (surveyed, or a TagSLAM pose prior: a
    ``PriorFactorPose3``; known tags fix the map frame, so no tag is made the origin),
    ``T_board_tag`` of a board's tags, ``T_body_tag`` of a moving body's tags (without a
    ``position`` its pose on the body is estimated; the body needs one tag with a pose).
    ``orientation`` is (qx, qy, qz, qw)."""

    id: int | None = None
    position: list[float] | None = None
    orientation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])
    sigma_rot: float = 1e-3
    sigma_trans: float = 1e-3


@dataclass
class MovingBodyConfig:
    """A dynamic body: its name, its tags, and its motion model between frames (off unless
    both sigmas are > 0: a zero-motion factor of these sigmas, rad and m). With odometry
    (``odometry_topic``: a nav_msgs/Odometry topic of the run's bag; or ``odometry_file``: a
    CSV ``stamp,x,y,z,qx,qy,qz,qw`` of ``T_odom_child``, relative to the sequence's folder), the
    body's poses are tied by its steps ``T_body_odom dT T_body_odom^-1`` (``odom_position``,
    ``odom_orientation``: ``T_body_odom``, the odometry's child frame on the body), each frame's
    step of ``odom_sigma_rot`` (rad) / ``odom_sigma_trans`` (m), TagSLAM's fixed noises; with
    ``odom_adaptive`` each step's noise is TagSLAM's adaptive one instead, as the rig's
    ``odometry.adaptive`` (:mod:`tagslam.backends.odometry_noise`), clamped to
    ``[odom_acceleration_min, odom_acceleration_max] dt^2`` (m/s^2) and the angular ones
    (rad/s^2). A body with odometry has a pose at every frame its odometry covers (the
    frames no camera sees it in carried by the odometry), without odometry at the frames it
    is seen in only."""

    name: str = ""
    tags: list[KnownTag] = field(default_factory=list)
    motion_sigma_rot: float = 0.0
    motion_sigma_trans: float = 0.0
    odometry_topic: str = ""
    odometry_file: str = ""
    odom_position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    odom_orientation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])
    odom_sigma_rot: float = 0.0
    odom_sigma_trans: float = 0.0
    odom_adaptive: bool = False
    odom_acceleration_min: float = 5.0
    odom_acceleration_max: float = 50.0
    odom_angular_acceleration_min: float = 5.0
    odom_angular_acceleration_max: float = 50.0

    def has_odometry(self) -> bool:
        return bool(self.odometry_topic or self.odometry_file)


@dataclass
class BodiesConfig:
    """``bodies``: see the module docstring."""

    moving: list[MovingBodyConfig] = field(default_factory=list)
    default: str = ""  # a moving body that the tags of no body and no map entry are on
    amnesia: bool = False
    static_rig: bool = False
    rig_position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rig_orientation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])
    rig_sigma_rot: float = 1e-6
    rig_sigma_trans: float = 1e-6
    # the last solve the map's corner refinement and the body graph's together (a moving rig,
    # no amnesia): backends/graph_joint.py; tests/test_graph_joint.py
    joint: bool = True
    # the moving bodies tracked during the run too, in an iSAM2 graph of their own (no
    # look-ahead; bodies/<name>_online.tum): backends/bodies_online.py; tests/test_bodies_online.py
    online: bool = True

    def tag_owner(self) -> dict[int, str]:
        """Tag id -> the moving body that lists it."""
        return {int(t.id): b.name for b in self.moving for t in b.tags if t.id is not None}

    def body_of(self, tag_id: int, map_tags: set[int]) -> str | None:
        """The moving body tag ``tag_id`` is on (``default`` for a tag that neither a body nor
        ``map_tags``, the known and board tags, list), None for a map tag."""
        owner = self.tag_owner().get(tag_id)
        if owner is not None:
            return owner
        return self.default or None if tag_id not in map_tags else None


def check_bodies(b: BodiesConfig, ignore: list[int], map_tags: set[int]) -> None:
    """ConfigError naming the first entry of ``bodies`` that cannot be used: a body without a
    name or without a posed tag, a tag on two bodies, in ``tags.ignore`` or a map tag
    (``map_tags``: known or on a board)."""
    seen: dict[int, str] = {}
    names: set[str] = set()
    for i, body in enumerate(b.moving):
        where = f"bodies.moving[{i}]"
        if not body.name or body.name in names:
            raise ConfigError(f"{where}: needs a 'name', once per body")
        names.add(body.name)
        _check_odometry(body, where)
        if not any(t.position is not None for t in body.tags):
            raise ConfigError(
                f"{where} ({body.name}): needs a tag with a pose on the body, or nothing fixes "
                "the body frame"
            )
        for j, t in enumerate(body.tags):
            tw = f"{where}.tags[{j}]"
            if t.id is None:
                raise ConfigError(f"{tw}: needs an 'id'")
            if t.id in seen or t.id in ignore or t.id in map_tags:
                what = f"also on {seen[t.id]}" if t.id in seen else "a map tag or ignored"
                raise ConfigError(f"{tw}: tag {t.id} is {what}")
            seen[t.id] = body.name
            if t.position is not None and (len(t.position) != 3 or len(t.orientation) != 4):
                raise ConfigError(f"{tw}: position needs 3 numbers and orientation 4")
            if not (t.sigma_rot > 0 and t.sigma_trans > 0):
                raise ConfigError(f"{tw}: sigma_rot and sigma_trans must be positive")
    if b.default and b.default not in names:
        raise ConfigError(f"bodies.default: {b.default} is not one of bodies.moving")
    if len(b.rig_position) != 3 or len(b.rig_orientation) != 4:
        raise ConfigError("bodies.rig_position needs 3 numbers and rig_orientation 4")
    if not (b.rig_sigma_rot > 0 and b.rig_sigma_trans > 0):
        raise ConfigError("bodies.rig_sigma_rot and rig_sigma_trans must be positive")


def _check_odometry(body: MovingBodyConfig, where: str) -> None:
    if not body.has_odometry():
        return
    if body.odometry_topic and body.odometry_file:
        raise ConfigError(f"{where} ({body.name}): odometry_topic or odometry_file, not both")
    if len(body.odom_position) != 3 or len(body.odom_orientation) != 4:
        raise ConfigError(
            f"{where} ({body.name}): odom_position needs 3 numbers and odom_orientation 4"
        )
    if body.odom_adaptive:
        for kind in ("", "angular_"):
            low = getattr(body, f"odom_{kind}acceleration_min")
            high = getattr(body, f"odom_{kind}acceleration_max")
            if not 0 < low <= high:
                raise ConfigError(
                    f"{where} ({body.name}): odom_{kind}acceleration_min {low:g} and _max "
                    f"{high:g} must be 0 < min <= max"
                )
    elif not (body.odom_sigma_rot > 0 and body.odom_sigma_trans > 0):
        raise ConfigError(
            f"{where} ({body.name}): odometry needs odom_sigma_rot and odom_sigma_trans > 0 "
            "(rad and m per frame), or odom_adaptive"
        )
