"""bfr.host"""
