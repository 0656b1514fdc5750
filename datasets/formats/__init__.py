"""Readers and writers of the world's event, IMU, trajectory and flow file formats.

One module per format (``ecd``, ``prophesee``, ``aedat2``, ``aedat3``, ``aedat4``, ``hdf5``,
``rosbag``, ``matlab``, ``flow_file``, ``trajectory_io``, ``mocap_io``, ``imu_io``), numba
kernels beside the reader that wraps them (``*_kernels``), and the text-table helpers the
text readers share (``text_table``). Which module opens a path is decided in
:mod:`pcaflow.datasets.registry`.
"""
