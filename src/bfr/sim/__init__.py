"""bfr.sim"""
