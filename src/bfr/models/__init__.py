"""bfr.models"""
