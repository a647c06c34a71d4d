"""jaxfml: on-the-fly active flow control via flow map learning, in JAX."""

__version__ = "0.1.0"


def _register_gym_envs() -> None:
    """Registers the Gymnasium environments when gymnasium is installed (by name only:
    nothing heavy is imported until ``gymnasium.make``)."""
    try:
        import gymnasium
    except ImportError:
        return
    envs = {"jaxfml/CylinderJet-v0": ("jaxfml.control.gym:CylinderJetEnv",
                                      "jaxfml.control.gym:CylinderJetVectorEnv"),
            "jaxfml/Surrogate-v0": ("jaxfml.control.gym:surrogate_env", None)}
    for env_id, (entry, vector) in envs.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=entry, vector_entry_point=vector)


_register_gym_envs()
