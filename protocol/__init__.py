"""koopmanflow.protocol"""
