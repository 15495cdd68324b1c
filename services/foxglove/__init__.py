"""The live view in Foxglove: every key of the robot, the arm's frames and geometry, parameters and a goal service.

``frames`` (the arm's frame transforms from the model's kinematics) and ``scene`` (the arm, table and
objects from the MJCF's own geoms, the wrenches as arrows) are pure and shared with the recorder, so a
recording opened in Foxglove shows the same arm as the live view. ``parameters`` maps the controller's
config onto Foxglove parameters, ``core`` turns the stack's messages into Foxglove messages, and ``node``
binds it to zenoh and to the Foxglove SDK's WebSocket server.
"""
