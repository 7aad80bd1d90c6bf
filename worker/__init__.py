"""dfd.worker"""
