"""agent/fusion"""
