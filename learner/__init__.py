"""dfd.learner"""
