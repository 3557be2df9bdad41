"""robot_agent"""
