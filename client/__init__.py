"""koopmanflow.client"""
