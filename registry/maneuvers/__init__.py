"""maneuvers"""
