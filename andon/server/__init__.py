"""The relighting service: stream and control endpoints, REST, lighting-state stores.

Never touches GL: frames are handed to the engine's owner thread.
"""
