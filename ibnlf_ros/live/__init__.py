"""The live view: a Foxglove WebSocket server beside a running controller (docs/live.md).

node.py is the ``live`` executable, the node ``ibnlf_live``: it serves the view with the
Foxglove SDK (imported only there), forwards the controller's topics at display rate and
relays the app's parameter sets to the controller's own set_parameters service.
channels.py holds what is shown as plain data (channel table, bounds, parameter changes,
the 3D scene), without ROS or the SDK; layouts.py generates the Foxglove layouts of
config/foxglove/. SceneUpdate.json is foxglove.SceneUpdate's JSON schema from the SDK.
"""
