"""What we know about MIKASA-Robo-VLA (``mikasa-robo-suite==1.0.0``): ids, families, oracles, conventions.

Data only (standard library): both sides import it. Facts come from reading the package (its
``vla/memory_envs``, ``vla/utils/apply_wrappers.py``, ``vla/benchmarking.py`` and the motion-planning
collector) and from running it here (``contextvla mikasa probe``; docs/mikasa.md).

- ``ENV_IDS``: the 97 ``*-VLA-v0`` ids the package registers with gymnasium.
- ``NOT_IN_WRAPPER_TABLE``: 7 of them that ``apply_mikasa_vla_wrappers`` (so the benchmark) refuses
  (``Unknown env_id``): registered, but not part of the 90-task benchmark.
- ``NOT_OFFLINE``: ids that cannot run on a machine without internet, with the reason (measured).
- ``ORACLE_IDS``: ids with a motion-planning oracle in ``vla/utils/motion_planning/`` (the
  collector's ``SUPPORTED_ENVS``); the others' published data come from RL-agent checkpoints that
  live on a hub.
- Seeds: the benchmark evaluates episode i of every task on seed ``START_SEED + i``
  (``benchmarking.START_SEED``, 50 episodes per task).
"""

from __future__ import annotations

CONTROL_MODE = "pd_ee_delta_pose"   # benchmarking.CONTROL_MODE
REWARD_MODE = "normalized_dense"     # benchmarking.REWARD_MODE
START_SEED = 4242424242              # benchmarking.START_SEED
EPISODES_PER_TASK = 50               # benchmarking.NUM_EPISODES_PER_TASK
BENCHMARK_IMAGE_SIZE = 128           # every env's base_camera and the Panda wrist camera
CONTROL_HZ = 20                      # ManiSkill's default control frequency, which every VLA env keeps

CAMERAS = {"front": "base_camera", "wrist": "hand_camera"}  # our name -> SAPIEN sensor name
STATE_NAMES = ["tcp_x", "tcp_y", "tcp_z", "tcp_roll", "tcp_pitch", "tcp_yaw", "gripper_opening"]
ACTION_NAMES = ["d_x", "d_y", "d_z", "d_rot_x", "d_rot_y", "d_rot_z", "gripper"]
STATE_DIM, ACTION_DIM = len(STATE_NAMES), len(ACTION_NAMES)


def conventions(fps: float = CONTROL_HZ) -> dict:
    """What the env declares (docs/CONTRACTS.md "Conventions"); checked against the policy's."""
    return {
        "image_orientation": "upright",   # SAPIEN renders row 0 = top (tests/test_mikasa.py checks it)
        "gripper": "+1=open",             # ManiSkill's Panda: +1 -> fingers at 0.04 m (open)
        "action_space": "ee_delta_pose",  # ManiSkill pd_ee_delta_pose, normalized to [-1, 1]
        "fps": int(fps) if float(fps).is_integer() else float(fps),
        "action_names": list(ACTION_NAMES),
        "state_names": list(STATE_NAMES),
    }


_SIZES = {
    "BatteriesCheckerEasy": ("-3", "-6", "-9", "-12", "-15"),
    "BatteriesCheckerHard": ("-3", "-6", "-9", "-12", "-15"),
    "BlinkCountButtonPressEasy": ("", "-Long"), "BlinkCountButtonPressMedium": ("", "-Long"),
    "BlinkCountButtonPressHard": ("", "-Long"),
    "BunchOfColors": ("3", "3-Long", "5", "5-Long", "7", "7-Long"),
    "SeqOfColors": ("3", "3-Long", "5", "5-Long", "7", "7-Long"),
    "ChainOfColors": ("3", "3-Long", "5", "5-Long", "7", "7-Long"),
    "FindImposterColor": ("3", "5", "9"), "FindImposterShape": ("3", "5", "9"),
    "FindImposterShapeAndColor": ("3x2", "3x3", "5x3"),
    "GatherAndRecall": ("1", "3", "5", "7", "9"),
    "Intercept": ("Slow", "Medium", "Fast"), "InterceptGrab": ("Slow", "Medium", "Fast"),
    "RememberColor": ("3", "3-Long", "5", "5-Long", "9", "9-Long"),
    "RememberShape": ("3", "3-Long", "5", "5-Long", "9", "9-Long"),
    "RememberShapeAndColor": ("3x2", "3x2-Long", "3x3", "3x3-Long", "5x3", "5x3-Long"),
    "RotateLenient": ("Pos", "PosNeg"), "RotateStrict": ("Pos", "PosNeg"),
    "ShellGameColorLampTouch": ("",), "ShellGamePick": ("",), "ShellGamePush": ("",), "ShellGameTouch": ("",),
    "ShellGameShuffleTouch": ("", "-Long"), "ShellGameShuffleColorLampTouch": ("", "-Long"),
    "TakeItBack": ("",),
    "TimedTransferEasy": ("", "-Long"), "TimedTransferMedium": ("", "-Long"), "TimedTransferHard": ("", "-Long"),
    "TraceShape": ("Easy", "Medium", "Hard"), "TraceShapeSeq": ("Easy", "Medium", "Hard"),
}
ENV_IDS: tuple[str, ...] = tuple(sorted(f"{stem}{size}-VLA-v0" for stem, sizes in _SIZES.items() for size in sizes))

NOT_IN_WRAPPER_TABLE = frozenset({
    "BatteriesCheckerEasy-9-VLA-v0", "BatteriesCheckerEasy-12-VLA-v0", "BatteriesCheckerEasy-15-VLA-v0",
    "BatteriesCheckerHard-9-VLA-v0", "BatteriesCheckerHard-12-VLA-v0", "BatteriesCheckerHard-15-VLA-v0",
    "ShellGamePick-VLA-v0",
})
BENCHMARK_IDS: tuple[str, ...] = tuple(i for i in ENV_IDS if i not in NOT_IN_WRAPPER_TABLE)

# family -> (what has to be remembered, the instruction's gist); the memory kinds as the MIKASA paper groups them
FAMILIES = {
    "ShellGame": ("object location under occluders (which cup hides the ball / colour)", "touch / push the cup"),
    "Intercept": ("object motion (velocity from several frames)", "intercept a rolling ball"),
    "Rotate": ("accumulated rotation (how far it has turned)", "rotate a peg by a given angle"),
    "TakeItBack": ("initial position", "push a cube to a target, then back where it was"),
    "RememberColor": ("object property: colour", "touch the cube of the colour shown before"),
    "RememberShape": ("object property: shape", "touch the object of the shape shown before"),
    "RememberShapeAndColor": ("object property: shape + colour", "touch the object shown before"),
    "FindImposter": ("set membership: which one was not shown", "touch the new object"),
    "BunchOfColors": ("capacity: a set of colours, any order", "touch every colour shown"),
    "SeqOfColors": ("capacity + order: a sequence of colours", "touch the colours in the order shown"),
    "ChainOfColors": ("capacity + order, chained", "touch the colours in the order shown, chained"),
    "BatteriesChecker": ("outcomes of own trials (which batteries lit the lamp)", "test batteries, keep the good"),
    "BlinkCountButtonPress": ("count: how many times a lamp blinked", "press the button that many times"),
    "TraceShape": ("procedure: a shape traced once", "trace the shape again"),
    "TraceShapeSeq": ("procedure: a sequence of shapes", "trace the shapes again, in order"),
    "TimedTransfer": ("timing: when to act (a shown delay)", "move the cube after the shown delay"),
    "GatherAndRecall": ("a colour flashed during a long manipulation", "press the button of that colour"),
}
_FAMILY_ORDER = sorted(FAMILIES, key=len, reverse=True)  # the longest stem first (ShellGame* before ...)


def family(env_id: str) -> str:
    """``"SeqOfColors5-Long-VLA-v0"`` -> ``"SeqOfColors"``; the ShellGame / Intercept / Rotate / ... variants
    share one family. Unknown ids raise ``KeyError`` naming the known families."""
    for stem in _FAMILY_ORDER:
        if env_id.startswith(stem):
            return stem
    raise KeyError(f"{env_id!r} is not a MIKASA-Robo VLA env id (families: {', '.join(sorted(FAMILIES))})")


def is_long(env_id: str) -> bool:
    return "-Long-" in env_id


def has_oracle(env_id: str) -> bool:
    """Whether the package ships a motion-planning oracle for it (the collector's ``SUPPORTED_ENVS``):
    BatteriesChecker 3 / 6, BlinkCount (all), the Long Remember* tasks, Bunch / Seq / ChainOfColors (all),
    the Long ShellGameShuffle tasks, TraceShape(Seq), TimedTransfer, GatherAndRecall."""
    fam = family(env_id)
    if fam == "BatteriesChecker":
        return env_id.split("-")[1] in ("3", "6")
    if fam in ("RememberColor", "RememberShape", "RememberShapeAndColor"):
        return is_long(env_id)
    if fam == "ShellGame":
        return env_id.startswith("ShellGameShuffle") and is_long(env_id)
    return fam in ("BlinkCountButtonPress", "BunchOfColors", "SeqOfColors", "ChainOfColors", "TraceShape",
                   "TraceShapeSeq", "TimedTransfer", "GatherAndRecall")


ORACLE_IDS: tuple[str, ...] = tuple(i for i in BENCHMARK_IDS if has_oracle(i))

# Why some ids cannot run on a machine without internet (measured with `contextvla mikasa probe --all`,
# docs/mikasa.md), and the text their error carries (tests/test_mikasa_side.py checks it still does).
LAMP = ("the lamp mesh vla/utils/objects/low_poly_light_bulb.glb that its scene loads is missing from the "
        "PyPI wheel (creation fails: 'cannot make canonical path')", "low_poly_light_bulb.glb")
YCB = ("it loads ManiSkill's YCB objects (asset_download_ids=['ycb']), which are downloaded on first use",
       "ycb")
_LAMP_STEMS = ("BatteriesChecker", "BlinkCountButtonPress", "GatherAndRecall", "TimedTransfer", "TraceShape")
_NOT_OFFLINE = {i: (YCB if i.startswith("ShellGame") else LAMP) for i in BENCHMARK_IDS
                if i.startswith(_LAMP_STEMS) or i.startswith("ShellGame")}
NOT_OFFLINE: dict[str, str] = {i: why for i, (why, _) in _NOT_OFFLINE.items()}
NOT_OFFLINE_SIGNATURES: dict[str, str] = {i: sig for i, (_, sig) in _NOT_OFFLINE.items()}


def offline_ids(ids=BENCHMARK_IDS) -> tuple[str, ...]:
    return tuple(i for i in ids if i not in NOT_OFFLINE)


def check_env_id(env_id: str) -> str:
    """The id itself, or a ValueError saying why it cannot be evaluated here."""
    if env_id not in ENV_IDS:
        close = [i for i in ENV_IDS if i.lower().startswith(env_id.split("-")[0].lower()[:6])][:8]
        raise ValueError(f"unknown MIKASA-Robo VLA env id {env_id!r}" + (f"; similar: {close}" if close else ""))
    if env_id in NOT_IN_WRAPPER_TABLE:
        raise ValueError(f"{env_id} is registered by mikasa-robo-suite but not in its benchmark's wrapper table "
                         "(apply_mikasa_vla_wrappers refuses it): not one of the 90 benchmark tasks")
    if env_id in NOT_OFFLINE:
        raise ValueError(f"{env_id} cannot run offline: {NOT_OFFLINE[env_id]}")
    return env_id
