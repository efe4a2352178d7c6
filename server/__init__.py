"""koopmanflow.server"""
