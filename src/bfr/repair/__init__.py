"""bfr.repair"""
