"""parscale server: scene, particle store, physical models, integrators and service."""
