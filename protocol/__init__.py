"""dfd.protocol"""
