"""dtamp: differentiable task assignment and motion planning.

Pick, place and handover emerge from one smooth Gauss-Newton solve over robot
and object trajectories and continuous robot-object association weights
(Envall, Poranne, Coros, "Differentiable Task Assignment and Motion Planning").

Typical use::

    import dtamp
    scene = dtamp.load_scene("scenes/paper/chain_2.yaml")
    result = dtamp.solve(scene)
    print(result.timeline())
    result.save("out/chain_2")
"""

from dtamp import _config  # noqa: F401  (float64 and the compilation cache, first)
from dtamp._api import solve
from dtamp._plan import Event, Result, extract_events
from dtamp._robot import RobotModel, RobotModelError, builtin_robot_models, load_robot_model, register_robot_model
from dtamp._scene import Scene, SceneError, demo_scene_path, load_scene, parse_scene
from dtamp._solver import IterationRecord, SolveReport
from dtamp._transcription import Problem, ResidualFamily, TranscriptionContext, build_problem, register_term

__all__ = [
    "Event",
    "IterationRecord",
    "Problem",
    "ResidualFamily",
    "Result",
    "RobotModel",
    "RobotModelError",
    "Scene",
    "SceneError",
    "SolveReport",
    "TranscriptionContext",
    "build_problem",
    "builtin_robot_models",
    "demo_scene_path",
    "extract_events",
    "load_robot_model",
    "load_scene",
    "parse_scene",
    "register_robot_model",
    "register_term",
    "solve",
]

__version__ = "0.1.0"
