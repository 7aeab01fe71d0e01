"""Write a tiny RealSense .bag (software device: Z16 depth + RGB8 colour) for the .bag reader's tests.

Needs pyrealsense2, which the package itself does not: ``pip install pyrealsense2`` in any venv, then
``python scripts/make_test_bag.py tests/fixtures/tiny.bag``. The scene: a board at 1.2 m and a 0.8 m square in
the middle, colour red on the square; 3 frames, 64×48, 30 fps, depth units 1 mm.
"""

import sys

import numpy as np
import pyrealsense2 as rs

WIDTH, HEIGHT, FPS, FRAMES = 64, 48, 30, 30


def _stream(kind, fmt, bpp, uid, intrinsics):
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = kind, 0, uid
    stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = WIDTH, HEIGHT, FPS, bpp, fmt
    stream.intrinsics = intrinsics
    return stream


def main(path: str) -> None:
    intrinsics = rs.intrinsics()
    intrinsics.width, intrinsics.height = WIDTH, HEIGHT
    intrinsics.fx = intrinsics.fy = 50.0
    intrinsics.ppx, intrinsics.ppy = (WIDTH - 1) / 2, (HEIGHT - 1) / 2
    intrinsics.model, intrinsics.coeffs = rs.distortion.none, [0.0] * 5
    device = rs.software_device()
    # Open3D's reader reads the camera's identity and refuses a recording without it
    for info, value in (
        (rs.camera_info.name, "Intel RealSense D435I"),
        (rs.camera_info.serial_number, "000000000000"),
        (rs.camera_info.firmware_version, "05.13.00.50"),
        (rs.camera_info.product_id, "0B3A"),
        (rs.camera_info.product_line, "D400"),
        (rs.camera_info.usb_type_descriptor, "3.2"),
    ):
        device.register_info(info, value)
    depth_sensor, color_sensor = device.add_sensor("Depth"), device.add_sensor("Color")
    depth_profile = depth_sensor.add_video_stream(_stream(rs.stream.depth, rs.format.z16, 2, 1, intrinsics))
    color_profile = color_sensor.add_video_stream(_stream(rs.stream.color, rs.format.rgb8, 3, 2, intrinsics))
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
    depth_profile.register_extrinsics_to(color_profile, identity)
    recorder = rs.recorder(path, device)
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    queue = rs.frame_queue(10)
    depth_sensor.start(queue)
    color_sensor.start(queue)
    depth = np.full((HEIGHT, WIDTH), 1200, np.uint16)
    depth[16:32, 24:40] = 800
    color = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    color[..., 1] = 120
    color[16:32, 24:40] = (220, 40, 30)
    for index in range(FRAMES):
        for sensor, profile, image, bpp in (
            (depth_sensor, depth_profile, depth, 2),
            (color_sensor, color_profile, color, 3),
        ):
            frame = rs.software_video_frame()
            frame.pixels = np.ascontiguousarray(image).tobytes()
            frame.bpp, frame.stride = bpp, WIDTH * bpp
            frame.timestamp = index * 1000 / FPS
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = index
            frame.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(frame)
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    del recorder


if __name__ == "__main__":
    main(sys.argv[1])
