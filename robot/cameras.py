"""The arm's two cameras (paper Sec. IV-C): an external Orbbec Femto Mega (1280 x 720 at 30 Hz) and a wrist Intel
RealSense D405 (640 x 480 at 30 Hz), each read by its own capture thread that keeps only the newest frame.

    camera = RealSense(serial=None).start()      # or Orbbec(), UVC(index), FakeCamera(render)
    stamp, image = camera.latest(size=(96, 96))   # time.monotonic of capture, (H, W, 3) uint8 RGB, resized
    camera.latest(after=stamp)                    # waits for a frame captured after that one
    camera.stop()

A camera stamps its frames with `clock` (time.monotonic); a lock-step simulation (robot/lockstep.py's World) gives
FakeCameras its simulated clock and keeps their frames itself, starting no thread: latest(..., sleep=world.sleep)
then waits on that clock, its sleeps running the simulation until a frame falls due.

The SDKs are optional imports: pyrealsense2 (pip install pyrealsense2), pyorbbecsdk (Orbbec's wheel for your
platform), OpenCV (pip install opencv-python) for any UVC camera; a missing one fails with a message saying
what to install. FakeCamera draws frames from a function, for the simulated arm and the tests. The capture
threads are daemons, joined with a timeout on stop(), so a camera that hangs cannot hang the program.

Exports: Camera, RealSense, Orbbec, UVC, FakeCamera, resize, open_camera.
"""
import threading
import time

import numpy as np

POLL = 0.005  # s between looks for a frame when latest() waits by sleeping


def resize(image, size):
    """(H, W, 3) uint8 -> (size[0], size[1], 3) uint8, bilinear (Pillow)."""
    from PIL import Image
    height, width = size
    if image.shape[:2] == (height, width):
        return image
    return np.asarray(Image.fromarray(image).resize((width, height), Image.BILINEAR))


class Camera:
    """A capture thread around grab() -> (H, W, 3) uint8 RGB or None; subclasses open() and close() a device.
    `clock` stamps the frames and ages them (latest's max_age)."""

    name = "camera"

    def __init__(self, clock=time.monotonic):
        self.clock = clock
        self._lock = threading.Condition()  # notified on every new frame
        self._stop = threading.Event()
        self._frame = None  # (stamp, image)
        self._thread = None
        self.error = None
        self.frames = 0

    def open(self):
        pass

    def grab(self):
        raise NotImplementedError

    def close(self):
        pass

    def start(self):
        self.open()
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        return self

    def _run(self):
        try:
            while not self._stop.is_set():
                self.capture()
        except Exception as error:  # noqa: BLE001 - kept and raised by latest()
            with self._lock:
                self.error = error
                self._lock.notify_all()

    def capture(self):
        """Grab one frame and keep it as the newest, stamped now: what the capture thread does in a loop."""
        self.keep(self.grab())

    def keep(self, image):
        """Keep an image (or nothing, for None) as the newest frame, stamped now by the camera's clock."""
        if image is not None:
            with self._lock:
                self._frame = (self.clock(), np.ascontiguousarray(image, dtype=np.uint8))
                self.frames += 1
                self._lock.notify_all()

    def latest(self, size=None, max_age=None, wait=1.0, after=None, sleep=None):
        """(stamp, image) of the newest frame, resized to size (H, W) if given; waits up to `wait` s for the first,
        or for one captured after the stamp `after`, so that two reads never return the same frame: on the capture
        thread's notice, or with `sleep`, on the camera's clock, calling sleep(POLL) between looks (a sleep that
        moves that clock: time.sleep beside time.monotonic, a lock-step world's). Raises RuntimeError if the
        capture thread died, no such frame came, or it is older than max_age seconds."""
        after = -np.inf if after is None else after

        def ready():
            return self.error is not None or self._frame is not None and self._frame[0] > after
        if sleep is not None:
            deadline = self.clock() + wait
            while not ready() and self.clock() < deadline:
                sleep(min(POLL, deadline - self.clock()))
        with self._lock:
            self._lock.wait_for(ready, timeout=0 if sleep is not None else wait)
            frame, error = self._frame, self.error
        if error is not None:
            raise RuntimeError(f"camera {self.name} failed: {error!r}")
        if frame is None or frame[0] <= after:
            raise RuntimeError(f"camera {self.name} gave no {'new ' if frame else ''}frame within {wait} s")
        stamp, image = frame
        age = self.clock() - stamp
        if max_age is not None and age > max_age:
            raise RuntimeError(f"camera {self.name}: newest frame is {age:.3f} s old (limit {max_age} s)")
        return stamp, resize(image, size) if size is not None else image

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


class RealSense(Camera):
    """Intel RealSense (the wrist D405) colour stream through pyrealsense2."""

    name = "realsense"

    def __init__(self, serial=None, width=640, height=480, fps=30):
        super().__init__()
        self.serial, self.width, self.height, self.fps = serial, width, height, fps

    def open(self):
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise ImportError("the RealSense camera needs pyrealsense2: pip install pyrealsense2") from None
        self.pipeline, config = rs.pipeline(), rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        self.pipeline.start(config)

    def grab(self):
        frames = self.pipeline.wait_for_frames(1000)
        color = frames.get_color_frame()
        return np.asanyarray(color.get_data()).copy() if color else None

    def close(self):
        if hasattr(self, "pipeline"):
            self.pipeline.stop()


class Orbbec(Camera):
    """Orbbec (the external Femto Mega) colour stream through pyorbbecsdk, asked for RGB at width x height."""

    name = "orbbec"

    def __init__(self, width=1280, height=720, fps=30):
        super().__init__()
        self.width, self.height, self.fps = width, height, fps

    def open(self):
        try:
            import pyorbbecsdk as ob
        except ImportError:
            raise ImportError("the Orbbec camera needs pyorbbecsdk: install Orbbec's pyorbbecsdk wheel for your "
                              "platform (pip install pyorbbecsdk)") from None
        self.pipeline, config = ob.Pipeline(), ob.Config()
        profiles = self.pipeline.get_stream_profile_list(ob.OBSensorType.COLOR_SENSOR)
        config.enable_stream(profiles.get_video_stream_profile(self.width, self.height, ob.OBFormat.RGB, self.fps))
        self.pipeline.start(config)

    def grab(self):
        frames = self.pipeline.wait_for_frames(1000)
        color = frames.get_color_frame() if frames is not None else None
        if color is None:
            return None
        data = np.frombuffer(color.get_data(), dtype=np.uint8)
        return data.reshape(color.get_height(), color.get_width(), 3).copy()

    def close(self):
        if hasattr(self, "pipeline"):
            self.pipeline.stop()


class UVC(Camera):
    """Any UVC camera through OpenCV (the fallback when a vendor SDK is missing), BGR converted to RGB."""

    name = "uvc"

    def __init__(self, index=0, width=None, height=None):
        super().__init__()
        self.index, self.width, self.height = index, width, height

    def open(self):
        try:
            import cv2
        except ImportError:
            raise ImportError("UVC cameras need OpenCV: pip install opencv-python") from None
        self.cv2, self.capture = cv2, cv2.VideoCapture(self.index)
        if not self.capture.isOpened():
            raise RuntimeError(f"OpenCV could not open camera {self.index}")
        if self.width and self.height:
            self.capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            self.capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)

    def grab(self):
        ok, frame = self.capture.read()
        return self.cv2.cvtColor(frame, self.cv2.COLOR_BGR2RGB) if ok else None

    def close(self):
        if hasattr(self, "capture"):
            self.capture.release()


class FakeCamera(Camera):
    """Frames from render() -> (H, W, 3) uint8 at `fps`, for the simulated arm and the tests, stamped by `clock`."""

    def __init__(self, render, fps=30.0, name="fake", clock=time.monotonic):
        super().__init__(clock)
        self.render, self.period, self.name = render, 1.0 / fps, name

    def grab(self):
        self._stop.wait(self.period)
        return self.render()


def open_camera(kind, **options):
    """A camera by name: realsense, orbbec, uvc (options: index), each unstarted."""
    kinds = {"realsense": RealSense, "orbbec": Orbbec, "uvc": UVC}
    if kind not in kinds:
        raise ValueError(f"unknown camera {kind!r}; choose one of {', '.join(kinds)}")
    return kinds[kind](**options)
