"""agent/frontend"""
