"""Safety shields: wrappers that minimally modify any agent's action so the env stays safe."""
