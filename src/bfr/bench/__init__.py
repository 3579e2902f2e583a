"""bfr.bench"""
