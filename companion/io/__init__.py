"""Transport edge: MAVLink link and vehicle state, time sync, camera sources, recorder. The only package that touches pymavlink, camera libraries, onnxruntime or depthai."""
