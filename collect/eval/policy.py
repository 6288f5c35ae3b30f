"""A policy trained by ``lerobot-train`` driving a rig (``collect eval``).

The policy is loaded through lerobot's own factory and processors (its ``pretrained_model``
folder). Once per frame interval of its dataset, the loop hands it the observation the export
makes (measured arm + end-effector joints, each camera's newest image resized to the policy's
input size); a worker thread runs lerobot's ``predict_action`` and publishes the action, which
stands for the next frame interval, as in the dataset. ``PolicyPipeline`` gives the loop that
action as its targets, so it goes through the same safety chain as an operator's command (joint,
velocity and workspace limits, the hand's self-collision check). A NaN action, or actions that stay
far from where the robot is, end the episode as aborted with the reason; a policy that falls
silent makes the robot hold. The pedal hands the robot back to the operator: the teleop pipeline
takes over (through preview and align) and the episode is marked intervened.
"""

from __future__ import annotations

import hashlib
import json
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from collect.teleop.pipeline import Targets

# An action whose arm joints are further than this from the measured arm (rad) is not followed;
# this many of them in a row end the episode.
MAX_ACTION_JUMP_RAD = 0.6
MAX_FAR_ACTIONS = 5


class PolicyError(ValueError):
    """A policy folder that cannot drive this rig: one line naming the folder and why."""


@dataclass
class PolicyInfo:
    path: Path
    type: str
    config_hash: str
    dataset: dict  # repo_id and root of the dataset it was trained on (train_config.json)
    fps: int
    action_space: str  # joint | ee (the dataset's convention)
    state_dim: int
    action_dim: int
    cameras: dict = field(default_factory=dict)  # camera name -> (height, width)
    # observation.environment_state's objects, in the dataset's order (empty: the policy takes none)
    env_objects: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "path": str(self.path),
            "type": self.type,
            "config_hash": self.config_hash,
            "dataset": self.dataset,
            "fps": self.fps,
            "action_space": self.action_space,
            "cameras": {k: list(v) for k, v in self.cameras.items()},
            "env_objects": list(self.env_objects),
        }


def find_pretrained(path: Path) -> Path:
    """The ``pretrained_model`` folder: given itself, a checkpoint, or a ``lerobot-train`` output."""
    path = Path(path)
    for cand in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file() and (cand / "model.safetensors").is_file():
            return cand
    raise PolicyError(f"{path}: no policy here (expected a lerobot-train pretrained_model folder with config.json)")


def policy_info(path: Path, cfg) -> PolicyInfo:
    """What the policy expects, from its config and the dataset it was trained on."""
    from lerobot.configs.types import FeatureType

    config_bytes = (path / "config.json").read_bytes()
    dataset, fps, action_space, env_names = {}, None, None, None
    train = path / "train_config.json"
    if train.is_file():
        d = json.loads(train.read_text()).get("dataset", {})
        dataset = {"repo_id": d.get("repo_id"), "root": d.get("root")}
        info = Path(d["root"]) / "meta" / "info.json" if d.get("root") else None
        if info is not None and info.is_file():
            meta = json.loads(info.read_text())
            fps = meta.get("fps")
            action_space = meta.get("collect", {}).get("action_space")
            env_names = meta.get("features", {}).get("observation.environment_state", {}).get("names")
    cameras, state_dim = {}, None
    for name, feat in cfg.input_features.items():
        if feat.type is FeatureType.VISUAL and name.startswith("observation.images."):
            cameras[name.removeprefix("observation.images.")] = tuple(feat.shape[1:3])
        elif name == "observation.state":
            state_dim = int(feat.shape[0])
    if state_dim is None:
        raise PolicyError(f"{path}: the policy takes no observation.state; collect gives it the robot's joints")
    action_dim = int(cfg.output_features["action"].shape[0])
    env_objects = []
    if "observation.environment_state" in cfg.input_features:
        # The export names it <object>.<x|y|z|qw|qx|qy|qz>: the objects, in order, every 7 values.
        env_dim = int(cfg.input_features["observation.environment_state"].shape[0])
        if not env_names or len(env_names) != env_dim or env_dim % 7:
            raise PolicyError(
                f"{path}: the policy takes observation.environment_state, but its dataset's meta/info.json "
                "does not name the objects (export it with collect export --with-sim-state)"
            )
        env_objects = [n.rsplit(".", 1)[0] for n in env_names[::7]]
    if action_space is None:  # no dataset metadata: the action's size tells
        action_space = "joint" if action_dim == state_dim else "ee"
    return PolicyInfo(
        path,
        cfg.type,
        hashlib.sha256(config_bytes).hexdigest()[:16],
        dataset,
        int(fps or 15),
        action_space,
        state_dim,
        action_dim,
        cameras,
        env_objects,
    )


def load_policy(path: Path, device: str = "cpu") -> tuple:
    """(policy, preprocessor, postprocessor, PolicyInfo), through lerobot's factory."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    path = find_pretrained(path)
    try:
        cfg = PreTrainedConfig.from_pretrained(path)
    except Exception as exc:  # draccus/JSON errors of a foreign or broken folder
        raise PolicyError(f"{path}: unreadable policy config ({type(exc).__name__}: {exc})") from None
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post, policy_info(path, cfg)


class PolicyRunner:
    """lerobot's ``predict_action`` on a worker thread: ``submit`` an observation (the newest one
    wins), ``latest`` the newest action and the time of the observation it answers."""

    def __init__(self, policy, pre, post, info: PolicyInfo, task: str, robot_type: str, device: str = "cpu"):
        import torch

        self.policy, self.pre, self.post, self.info = policy, pre, post, info
        self.task, self.robot_type = task, robot_type
        self.device = torch.device(device)
        self._cv = threading.Condition()
        self._obs: tuple[int, dict] | None = None
        self._action: tuple[int, np.ndarray] | None = None
        self.inferences = 0
        self.error = ""
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="policy", daemon=True)
        self._thread.start()

    def reset(self) -> None:
        """A new episode: the policy's own queues (action chunks) and the last action go."""
        with self._cv:
            self._obs, self._action = None, None
            self.policy.reset()

    def submit(self, t_ns: int, observation: dict) -> None:
        with self._cv:
            self._obs = (t_ns, observation)
            self._cv.notify()

    def latest(self) -> tuple[int, np.ndarray] | None:
        return self._action

    def _run(self) -> None:
        from lerobot.utils.control_utils import predict_action

        while True:
            with self._cv:
                while self._obs is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                t_ns, obs = self._obs
                self._obs = None
            try:
                action = predict_action(
                    obs, self.policy, self.device, self.pre, self.post, False, self.task, self.robot_type
                )
                out = np.asarray(action.detach().cpu().numpy(), float).reshape(-1)
            except Exception as exc:  # a failing policy is reported by the loop, never a dead thread
                self.error = f"{type(exc).__name__}: {exc}"
                continue
            self.inferences += 1
            self._action = (t_ns, out)

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=5)


class PolicyPipeline:
    """The loop's pipeline while a policy drives: the policy's newest action as the targets;
    after the operator intervenes (the pedal), the teleop pipeline's."""

    def __init__(
        self, rig, runner: PolicyRunner, teleop, stall_s: float = 1.0, max_jump_rad: float = MAX_ACTION_JUMP_RAD
    ):
        self.rig, self.runner, self.teleop = rig, runner, teleop
        self.max_jump_rad = max_jump_rad
        self.mapper = teleop.mapper  # the loop anchors through it after an intervention
        self.period_ns = int(1e9 / runner.info.fps)
        self.stall_ns = int(stall_s * 1e9)
        self.cameras = {}
        for name, (h, w) in runner.info.cameras.items():
            cam = next((c for c in rig.cameras if c.name == name), None)
            if cam is None:
                raise PolicyError(
                    f"{runner.info.path}: the policy looks through camera {name!r}; this rig has "
                    f"{', '.join(c.name for c in rig.cameras) or 'no cameras'}"
                )
            self.cameras[name] = (cam, (w, h))
        if runner.info.env_objects:
            physics = getattr(rig, "physics", None)
            have = set(physics.poses()) if physics is not None else set()
            missing = [o for o in runner.info.env_objects if o not in have]
            if missing:
                world = f"this rig's world has {', '.join(sorted(have)) or 'no objects'}" if physics else "no sim world"
                raise PolicyError(f"{runner.info.path}: the policy reads the poses of {', '.join(missing)}; {world}")
        n = len(rig.kin.lower)
        if runner.info.state_dim != n + rig.adapter.dof:
            raise PolicyError(
                f"{runner.info.path}: the policy's state has {runner.info.state_dim} values; this rig's arm and "
                f"end effector have {n} + {rig.adapter.dof}"
            )
        self.n_arm = n
        from collect.teleop.ik import DlsIk

        self.ik = DlsIk(rig.kin) if runner.info.action_space == "ee" else None
        self.reset()

    @property
    def ik_failures(self) -> int:
        return self.teleop.ik_failures + self._ik_failures

    def reset(self) -> None:
        self.teleop.reset()
        self.runner.reset()
        self.intervened = False
        self.intervened_at_ns: int | None = None
        self.fault = ""
        self.far_actions = self.actions_used = self.holds = 0
        self._ik_failures = 0
        self._next_obs_ns: int | None = None
        self._last_t: int | None = None

    def anchor(self, body, arm_q) -> None:
        self.teleop.anchor(body, arm_q)

    def on_pedal(self, t_ns: int) -> None:
        """The operator takes the robot back: teleop from here (through preview and align)."""
        if not self.intervened:
            self.intervened, self.intervened_at_ns = True, t_ns

    def observation(self) -> dict:
        import cv2

        state = np.concatenate([self.rig.arm.read_q(), self.rig.ee.read_q()]).astype(np.float32)
        obs = {"observation.state": state}
        if self.runner.info.env_objects:  # the sim world's object poses, laid out as the export did
            poses = self.rig.physics.poses()
            obs["observation.environment_state"] = np.array(
                [v for o in self.runner.info.env_objects for v in (*poses[o][0], *poses[o][1])], np.float32
            )
        for name, (cam, size) in self.cameras.items():
            frame = cam.latest
            if frame is None or frame.color is None:
                return {}
            img = frame.color
            if (img.shape[1], img.shape[0]) != size:
                img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)  # as the export resized it
            obs[f"observation.images.{name}"] = img
        return obs

    def step(self, body, glove, q_seed) -> Targets:
        if self.intervened:
            return self.teleop.step(body, glove, q_seed)
        now = self.rig.clock.now_ns()
        if self._next_obs_ns is None or now >= self._next_obs_ns:
            obs = self.observation()
            if obs:
                self.runner.submit(now, obs)
                self._next_obs_ns = (self._next_obs_ns or now) + self.period_ns
                if self._next_obs_ns < now:
                    self._next_obs_ns = now + self.period_ns
        if self.runner.error:
            self.fault = f"the policy failed: {self.runner.error}"
        got = self.runner.latest()
        q_arm = np.asarray(q_seed, float)
        q_ee = self.rig.ee.read_q()
        if got is None or now - got[0] > self.stall_ns:
            self.holds += got is not None
            return self._targets(q_arm, q_ee, ok=got is None)
        t, action = got
        if action.shape != (self.runner.info.action_dim,) or not np.all(np.isfinite(action)):
            self.fault = f"the policy's action is not {self.runner.info.action_dim} finite numbers: {action[:6]}..."
            return self._targets(q_arm, q_ee, ok=False)
        arm, ee = self._joint_targets(action, q_arm)
        measured = self.rig.arm.read_q()
        if arm is None or np.max(np.abs(arm - measured)) > self.max_jump_rad:
            if t != self._last_t:
                self.far_actions += 1
                self._last_t = t
            if self.far_actions >= MAX_FAR_ACTIONS:
                far = "out of reach" if arm is None else f"{np.max(np.abs(arm - measured)):.2f} rad"
                self.fault = (
                    f"the policy's actions stayed far from the robot ({far} from the measured arm, "
                    f"{MAX_FAR_ACTIONS} in a row; at most {self.max_jump_rad:g} rad)"
                )
            return self._targets(q_arm, q_ee, ok=False)
        if t != self._last_t:
            self.far_actions = 0
            self.actions_used += 1
            self._last_t = t
        return self._targets(arm, ee, ok=True)

    def _joint_targets(self, action: np.ndarray, q_seed) -> tuple[np.ndarray | None, np.ndarray]:
        if self.ik is not None:
            pos, c0, c1 = action[:3], action[3:6], action[6:9]
            x = c0 / max(np.linalg.norm(c0), 1e-9)  # the 6D rotation back to a rotation matrix
            y = c1 - x * (x @ c1)
            y /= max(np.linalg.norm(y), 1e-9)
            R = np.stack([x, y, np.cross(x, y)], axis=1)
            q, ok, _err = self.ik.solve(pos, R, q_seed)
            if not ok:
                self._ik_failures += 1
                return None, action[9:]
            return np.asarray(q, float), action[9:]
        return action[: self.n_arm], action[self.n_arm :]

    def _targets(self, arm, ee, ok: bool) -> Targets:
        pos, R = self.rig.kin.fk(arm)
        return Targets(np.asarray(arm, float), np.asarray(ee, float), pos, R, pos, ok, 0.0)

    def summary(self) -> dict:
        return {
            "intervened": self.intervened,
            "intervened_at_ns": self.intervened_at_ns,
            "actions_used": self.actions_used,
            "inferences": self.runner.inferences,
            "holds": self.holds,
            "fault": self.fault,  # why the policy's episode was aborted ("": it was not)
        }
