"""koopmanflow.policy"""
