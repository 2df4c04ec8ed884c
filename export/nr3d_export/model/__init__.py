"""The NoReal3D policy, one file per stage of the paper's pipeline (read in this order):

pseudo_points (normalise, invert, back-project) -> depth_net (M_depth) -> backbones (E_2d, E_3d) -> layers ->
fusion -> act / diffusion (heads) -> policy (assembles them: loss, robot-units forward) -> torch_policy
(the project's ``Policy`` interface over a torch model).
"""
