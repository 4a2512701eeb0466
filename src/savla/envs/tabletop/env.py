"""``TabletopEnv``: one task of the tabletop suite as a Gymnasium environment.

Observation and ``info`` follow :mod:`savla.envs.contract`. Each step applies one OSC_POSE-like
action (see :mod:`savla.envs.tabletop.robot`), integrates 50 ms of physics, renders both cameras
with one reused renderer, and evaluates the task predicate. The reward is sparse (1 on success);
dense rewards live in ``savla.rewards`` and read ``info["geometry"]``.
"""

from __future__ import annotations

import hashlib

import logging
import os

os.environ.setdefault("MUJOCO_GL", "egl")
# CPU rasteriser (Mesa llvmpipe): one render thread is fastest for small images and for one env
# per core; set LP_NUM_THREADS before the first env is made to change it.
os.environ.setdefault("LP_NUM_THREADS", "1")
logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL announces optional speedups at INFO

import time  # noqa: E402
from typing import Any, Final  # noqa: E402

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from savla.envs import contract  # noqa: E402
from savla.envs import perturbations as pert  # noqa: E402
from savla.envs.config import EnvConfig, split_env_kwargs  # noqa: E402
from savla.envs.tabletop import camera as cam  # noqa: E402
from savla.envs.tabletop import rotations as rot  # noqa: E402
from savla.envs.tabletop.expert import TabletopExpert  # noqa: E402
from savla.envs.tabletop.predicates import placed  # noqa: E402
from savla.envs.tabletop.robot import ControlConfig, Robot  # noqa: E402
from savla.envs.tabletop.scene import KINDS, RenderSettings, build_mjcf  # noqa: E402
from savla.envs.tabletop.tasks import TASKS, TaskSpec, sample_layout  # noqa: E402
from savla.errors import SavlaError  # noqa: E402

log = logging.getLogger(__name__)

HOME_POS: Final = np.array([0.0, 0.1, 0.22])  # unperturbed initial eef position (m)
HOME_JITTER_POS: Final = 0.01  # per-seed jitter of the initial eef position (m)
HOME_JITTER_YAW: Final = 0.05  # per-seed jitter of the initial eef yaw (rad)
DEFAULT_MAX_STEPS: Final = 160  # 8 s at 20 Hz
CAMERA_OPTION_KEYS: Final = ("azimuth", "elevation", "distance_scale", "roll", "pitch", "yaw")


class TabletopEnv(gym.Env):
    """A language-conditioned pick-and-place task with real contacts and two RGB cameras."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": contract.CONTROL_HZ}

    def __init__(
        self,
        task: str,
        env: EnvConfig | None = None,
        *,
        perturb: str | None = None,
        render_mode: str | None = None,
        shadows: bool = False,
        msaa: int = 0,
        terminate_on_success: bool = True,
        control: ControlConfig | None = None,
        vector_index: int | None = None,
        **settings: Any,
    ) -> None:
        """``env``: image size, step limit, depth, camera parameters, video size (validated there);
        keywords named like its fields (``gym.make(id, image_size=16)``) are applied over it."""
        env, unknown = split_env_kwargs(env, settings)
        if unknown:
            raise SavlaError(f"TabletopEnv got unknown settings {sorted(unknown)}; see savla.envs.EnvConfig")
        if env.suite != "tabletop":
            raise SavlaError(f"TabletopEnv plays the tabletop suite, not '{env.suite}'; use savla.envs.make_env")
        if task not in TASKS:
            raise SavlaError(f"unknown tabletop task '{task}'; run 'savla envs list' to see the {len(TASKS)} tasks")
        image_size, video_size = env.image_size, env.video_size
        if msaa < 0:
            raise SavlaError(f"msaa must be >= 0, got {msaa}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise SavlaError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task: TaskSpec = TASKS[task]
        self.perturb = pert.parse_perturb(perturb)
        self.image_size = image_size
        self.depth = env.depth
        self.camera_params = env.camera_params
        self.max_steps = env.max_steps or DEFAULT_MAX_STEPS
        self.render_mode = render_mode
        self.terminate_on_success = terminate_on_success
        self.vector_index = vector_index  # position in a vector env: picks per-env reset options
        self.render_settings = RenderSettings(shadows=shadows, msaa=msaa, max_size=max(640, image_size))

        control = control or ControlConfig()
        timestep = 1.0 / (contract.CONTROL_HZ * control.substeps)
        xml = build_mjcf(list(self.task.objects), self.render_settings, timestep)
        self.fingerprint = hashlib.sha1(f"{xml}|{control!r}".encode()).hexdigest()[:16]
        """Identity of this task's scene and controller: demos recorded with another
        fingerprint come from another version of the env and are a silent distribution shift."""
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.robot = Robot(self.model, self.data, control)
        self._ids()
        self.renderer = mujoco.Renderer(self.model, image_size, image_size)
        # recorded videos only: the agentview at a size a person can see; observations never use it
        self.video_renderer = None if video_size is None else mujoco.Renderer(self.model, video_size, video_size)
        for renderer in (self.renderer, self.video_renderer):
            if renderer is not None:
                flags = renderer.scene.flags
                flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
                flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
                flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False

        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(contract.ACTION_DIM,), dtype=np.float32)
        self.observation_space = self._make_observation_space()
        self._steps = 0
        self._last_obs: dict[str, Any] | None = None
        self._timing = {"physics_s": 0.0, "render_s": 0.0, "cpu_s": 0.0, "steps": 0}
        self.sample: int = 0
        self.episode_perturb: tuple[str, int] | None = self.perturb
        self.camera_offset = pert.CameraOffset()
        self.dest_yaw = 0.0
        self._expert: TabletopExpert | None = None  # built on first expert_action() call
        self.render_images = True
        """False: steps keep the previous camera images (a chunk's inner steps, which no policy
        sees); :meth:`refresh_observation` renders the current state again."""

    # --- setup -----------------------------------------------------------------------------------
    def _ids(self) -> None:
        m = self.model
        body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        self.cam_ids = {v: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, v) for v in contract.VIEWS}
        self.body_ids = {o.name: body(o.name) for o in self.task.objects}
        self.free_qpos: dict[str, int] = {}
        self.free_qvel: dict[str, int] = {}
        for o in self.task.objects:
            if KINDS[o.kind].graspable:
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{o.name}_joint")
                self.free_qpos[o.name] = int(m.jnt_qposadr[j])
                self.free_qvel[o.name] = int(m.jnt_dofadr[j])
        target_body = self.body_ids[self.task.target]
        self.target_geoms = np.flatnonzero(m.geom_bodyid == target_body)
        self.target_kind = KINDS[self.task.kind(self.task.target)]
        self.dest_kind = self.task.kind(self.task.destination)

    def _make_observation_space(self) -> gym.spaces.Dict:
        return contract.observation_space(self.image_size, self.depth, self.camera_params)

    @property
    def instruction(self) -> str:
        return self.task.instruction

    # --- episode ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start an episode.

        ``options``: ``sample`` (int, names the perturbation; drawn from the seed if absent),
        ``perturb`` ("family:level" or None, overrides the env's perturbation for this episode),
        ``camera`` (dict of :class:`~savla.envs.perturbations.CameraOffset` fields: offsets from the
        nominal agentview pose in degrees / a distance ratio; overrides any camera perturbation),
        ``perturb_scale`` (float in [0, 1], default 1: a camera or robot_init perturbation's offset
        times this, same direction; the steps of a training curriculum from the nominal start to the
        perturbed one). In a vector env each option may also be a list with one entry per env (the same options
        dict reaches every worker; each env takes the entry at its ``vector_index``).
        """
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"sample", "perturb", "camera", "perturb_scale"})
        if unknown:
            raise SavlaError(f"unknown reset option '{unknown[0]}'; known: sample, perturb, camera, perturb_scale")
        for key, value in list(options.items()):
            if isinstance(value, (list, tuple, np.ndarray)):
                if self.vector_index is None or not 0 <= self.vector_index < len(value):
                    raise SavlaError(f"reset option '{key}' is a list: give one entry per env of the vector env")
                options[key] = value[self.vector_index]
        # independent streams, so that how much one part draws never shifts another part
        sample_seed, layout_seed, robot_seed = self.np_random.integers(0, 2**63 - 1, size=3)
        self.sample = int(options["sample"]) if "sample" in options else int(sample_seed % (2**31 - 1))
        self.episode_perturb = pert.parse_perturb(options["perturb"]) if "perturb" in options else self.perturb
        family, level = self.episode_perturb or (None, 0)
        scale = float(options.get("perturb_scale", 1.0))
        if not 0.0 <= scale <= 1.0:
            raise SavlaError(f"reset option perturb_scale must be in [0, 1], got {scale}")
        if scale != 1.0 and family not in pert.SCALABLE_FAMILIES:
            raise SavlaError(f"perturb_scale scales a {' or '.join(pert.SCALABLE_FAMILIES)} perturbation, not {family or 'none'}")

        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        prng = pert.perturbation_rng(self.task.name, "layout", level, self.sample) if family == "layout" else None
        layout = sample_layout(self.task, np.random.default_rng(layout_seed), prng, level if family == "layout" else 0)
        for o in self.task.objects:
            x, y = layout.pos[o.name]
            q = rot.yaw_quat(layout.yaw[o.name])
            if o.name in self.free_qpos:
                a = self.free_qpos[o.name]
                d.qpos[a : a + 3] = (x, y, KINDS[o.kind].half_height + 5e-4)
                d.qpos[a + 3 : a + 7] = q
            else:
                m.body_pos[self.body_ids[o.name]] = (x, y, 0.0)
                m.body_quat[self.body_ids[o.name]] = q
        self.dest_yaw = layout.yaw[self.task.destination]

        robot_rng = np.random.default_rng(robot_seed)
        pos = HOME_POS + robot_rng.uniform(-HOME_JITTER_POS, HOME_JITTER_POS, size=3)
        quat = rot.yaw_quat(float(robot_rng.uniform(-HOME_JITTER_YAW, HOME_JITTER_YAW)))
        if family == "robot_init":
            off = pert.scaled_robot_init_offset(pert.robot_init_offset(self.task.name, level, self.sample), scale)
            pos = pos + np.asarray(off.dpos)
            quat = rot.quat_mul(rot.axis_angle_to_quat(np.asarray(off.drot)), quat)
        pos = np.clip(pos, self.robot.low, self.robot.high)
        self.robot.reset(pos, quat)

        self.camera_offset = (pert.scaled_camera_offset(pert.camera_offset(self.task.name, level, self.sample), scale)
                              if family == "camera" else pert.CameraOffset())
        if "camera" in options:
            self.camera_offset = _camera_option(options["camera"])
        cpos, cquat = cam.agentview_pose(self.camera_offset)
        m.cam_pos[self.cam_ids["agentview"]] = cpos
        m.cam_quat[self.cam_ids["agentview"]] = cquat
        mujoco.mj_forward(m, d)
        log.debug("reset %s: sample %d, perturbation %s", self.task.name, self.sample, self.episode_perturb)

        self._steps = 0
        if self._expert is not None:
            self._expert.reset()
        obs = self.refresh_observation()  # a new episode always renders its first frame
        return obs, self._info(self.geometry())

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (contract.ACTION_DIM,):
            raise SavlaError(f"action must have shape ({contract.ACTION_DIM},), got {action.shape}")
        c0 = time.process_time()
        t0 = time.perf_counter()
        self.robot.step(action)
        self.robot.update_cosmetics()
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._timing["physics_s"] += time.perf_counter() - t0
        self._steps += 1
        geometry = self.geometry()
        obs = self._observe()
        success = bool(geometry["success"])
        terminated = success and self.terminate_on_success
        truncated = self._steps >= self.max_steps and not terminated
        self._timing["cpu_s"] += time.process_time() - c0
        return obs, float(success), terminated, truncated, self._info(geometry)

    # --- observation / info ----------------------------------------------------------------------
    def refresh_observation(self) -> dict[str, Any]:
        """The observation of the current state, rendered now (after steps with ``render_images`` off)."""
        keep, self.render_images = self.render_images, True
        try:
            return self._observe()
        finally:
            self.render_images = keep

    def _observe(self) -> dict[str, Any]:
        if not self.render_images and self._last_obs is not None:
            obs = dict(self._last_obs, proprio=self.robot.proprio())  # images (and matrices) of the last render
            self._last_obs = obs
            return obs
        t0 = time.perf_counter()
        r, d = self.renderer, self.data
        obs: dict[str, Any] = {}
        for v in contract.VIEWS:
            r.update_scene(d, camera=self.cam_ids[v])
            obs[v] = r.render()
        if self.depth:
            r.enable_depth_rendering()
            for v in contract.VIEWS:
                r.update_scene(d, camera=self.cam_ids[v])
                obs[f"{v}_depth"] = r.render().astype(np.float32)
            r.disable_depth_rendering()
        self._timing["render_s"] += time.perf_counter() - t0
        self._timing["steps"] += 1
        obs["proprio"] = self.robot.proprio()
        obs["instruction"] = self.task.instruction
        if self.camera_params:
            for v in contract.VIEWS:
                cid = self.cam_ids[v]
                obs[f"{v}_K"] = cam.intrinsics(float(self.model.cam_fovy[cid]), self.image_size, self.image_size)
                obs[f"{v}_T"] = cam.extrinsics(d, cid)
        self._last_obs = obs
        return obs

    def object_pos(self, name: str) -> np.ndarray:
        """World position of an object's body (privileged)."""
        if name in self.free_qpos:
            a = self.free_qpos[name]
            return self.data.qpos[a : a + 3].copy()
        return self.model.body_pos[self.body_ids[name]].copy()

    def object_quat(self, name: str) -> np.ndarray:
        if name in self.free_qpos:
            a = self.free_qpos[name]
            return self.data.qpos[a + 3 : a + 7].copy()
        return self.model.body_quat[self.body_ids[name]].copy()

    def expert_action(self) -> np.ndarray:
        """The scripted expert's next action (7,) for the current state.

        The env keeps its own expert and resets it with every episode, so demos can be collected
        inside vector-env workers: ``venv.call("expert_action")`` gives one action per env.
        """
        if self._expert is None:
            self._expert = TabletopExpert(self)
        return self._expert.act({}, {"geometry": self.geometry()})

    def set_object_pos(self, name: str, pos: np.ndarray) -> None:
        """Teleport a pickable object (at rest, upright orientation kept) and recompute the state."""
        if name not in self.free_qpos:
            raise SavlaError(f"'{name}' is not a pickable object of task {self.task.name}")
        a, v = self.free_qpos[name], self.free_qvel[name]
        self.data.qpos[a : a + 3] = pos
        self.data.qvel[v : v + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def geometry(self) -> dict[str, Any]:
        """``info["geometry"]`` of the current state (see :mod:`savla.envs.contract`)."""
        obj = self.object_pos(self.task.target)
        dest_body = self.object_pos(self.task.destination)
        dest = dest_body + np.array([0.0, 0.0, KINDS[self.dest_kind].top])
        left, right = self.robot.finger_contacts(self.target_geoms)
        opening = self.robot.gripper_opening
        eef = self.robot.eef_pos
        # held: both fingers on the object, not fully closed, object near the grip point
        grasped = left and right and opening > 0.05 and float(np.linalg.norm(obj - eef)) < 0.05
        v = self.free_qvel[self.task.target]
        speed = float(np.linalg.norm(self.data.qvel[v : v + 3]))
        success = placed(self.dest_kind, obj, self.target_kind.half_height, speed, dest_body, self.dest_yaw, left or right)
        return {
            "eef_pos": eef.astype(np.float32),
            "obj_pos": obj.astype(np.float32),
            "dest_pos": dest.astype(np.float32),
            "gripper_opening": opening,
            "grasped": bool(grasped),
            "obj_contact": bool(left or right),
            "success": bool(success),
        }

    def _info(self, geometry: dict[str, Any]) -> dict[str, Any]:
        return {"geometry": geometry, "success": geometry["success"], "sample": self.sample}

    # --- rendering / misc ------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """Both views side by side (``rgb_array``), the same pixels as the last observation."""
        if self.render_mode != "rgb_array":
            return None
        if self._last_obs is None:
            raise SavlaError("call reset() before render()")
        return contract.side_by_side(self._last_obs)

    def video_frame(self) -> np.ndarray:
        """The agentview of the current state at ``video_size`` (video_size, video_size, 3) uint8,
        for recorded videos; the observation keeps the policy's ``image_size``."""
        if self.video_renderer is None:
            raise SavlaError("video_frame needs the env built with video_size=N")
        self.video_renderer.update_scene(self.data, camera=self.cam_ids["agentview"])
        return self.video_renderer.render()

    def timing(self, reset: bool = True) -> dict[str, float]:
        """Mean wall milliseconds per step in physics and rendering since the last call, and the
        process CPU milliseconds per ``step`` (all threads; robust to other load on the machine)."""
        t = self._timing
        n = max(int(t["steps"]), 1)
        out = {
            "physics_ms": 1e3 * t["physics_s"] / n,
            "render_ms": 1e3 * t["render_s"] / n,
            "cpu_ms": 1e3 * t["cpu_s"] / n,
            "steps": float(t["steps"]),
        }
        if reset:
            self._timing = {"physics_s": 0.0, "render_s": 0.0, "cpu_s": 0.0, "steps": 0}
        return out

    def close(self) -> None:
        for name in ("renderer", "video_renderer"):
            renderer = getattr(self, name, None)
            if renderer is not None:
                renderer.close()
                setattr(self, name, None)


def _camera_option(value: Any) -> pert.CameraOffset:
    if not isinstance(value, dict):
        raise SavlaError("reset option 'camera' must be a dict like {'azimuth': 30, 'elevation': 5}")
    unknown = sorted(set(value) - set(CAMERA_OPTION_KEYS))
    if unknown:
        raise SavlaError(f"unknown camera option '{unknown[0]}'; known: {', '.join(CAMERA_OPTION_KEYS)}")
    try:
        fields = {k: float(v) for k, v in value.items()}
    except (TypeError, ValueError):
        raise SavlaError("camera options must be numbers") from None
    if fields.get("distance_scale", 1.0) <= 0:
        raise SavlaError("camera distance_scale must be positive")
    return pert.CameraOffset(**fields)
