"""Policy v2: the ViVLA sequence on semantic-flow tokens, with end-effector action chunks (ROS-free).

* ``features``: a demo's ``SemanticFlow`` -> per-track demo tokens; an instruction -> word ids; the agent's own
  flow so far (``AgentMemory``: its scene's object slots, their live positions, what the arm has touched, a short
  TCP history).
* ``model``: ``TokenViVLA``, one parallel pass from (demo, scene, instruction, agent) tokens to the plan (per task
  step: primitive, object, goal), the stage, demo / agent latent actions and an end-effector chunk. The plan
  queries attend to the demo, the scene's first-frame object tokens and the instruction only, never the arm.
* ``train``: the training loop on a ``vivla datagen tokens`` dataset.
"""
