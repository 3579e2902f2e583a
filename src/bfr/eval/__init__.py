"""bfr.eval"""
