"""koopmanflow.envs"""
