"""
The node's process: set-up, the spin loop, and a clean end on signals and bad parameters.

Shared by every node of the package (the pruner, its managed form, the forecaster).
"""

import gc
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from wta_pruner.pruner.errors import one_line
from wta_pruner.ros.parameters import ConfigurationError


def spin_until_shutdown(node: Node, period_s: float = 0.1) -> None:
    """
    Spin ``node`` until the context shuts down (SIGINT, SIGTERM, rclpy.shutdown).

    A plain ``rclpy.spin`` can block for good when the signal arrives while the node is
    still starting up (seen with a model being loaded): polling ``rclpy.ok`` between
    short waits ends the process within ``period_s`` either way.

    An exception out of a callback that the node did not catch itself (rclpy's own
    service callbacks raise some: a lifecycle transition id that does not exist in the
    current state) is counted and logged, and spinning goes on.
    """
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while node.context.ok():
            try:
                executor.spin_once(timeout_sec=period_s)
            except (KeyboardInterrupt, ExternalShutdownException):
                raise
            except Exception as error:
                record = getattr(node, 'record_error', None)  # the pruner nodes count them
                if record is not None:
                    record('callback', error)
                else:
                    node.get_logger().error(f'survived {one_line(error)}')
    finally:
        executor.shutdown()


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 256 << 20) -> bool:
    """
    Make glibc keep freed memory for reuse instead of returning it to the kernel.

    Every message allocates and frees arrays of up to megabytes. With glibc's defaults
    many of them are fresh mmaps that page-fault on first touch: measured here, that
    was about a third of the node's time on a 6.6 MB message. This raises the mmap and
    trim thresholds for the whole process (so also for rclpy's buffers); the price is
    resident memory kept at its high-water mark. Return false where it cannot be done.
    """
    import ctypes
    import ctypes.util
    mallopt_trim_threshold, mallopt_mmap_threshold = -1, -3  # M_TRIM_THRESHOLD, M_MMAP_...
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        return bool(libc.mallopt(mallopt_mmap_threshold, mmap_threshold)
                    and libc.mallopt(mallopt_trim_threshold, trim_threshold))
    except (OSError, AttributeError):  # not glibc
        return False


def run_node(make_node, program: str, args=None) -> int:
    """
    Init rclpy, build the node with ``make_node()``, spin it until shutdown, clean up.

    A :class:`ConfigurationError` while building becomes a one-line error and exit
    status 1; SIGINT and SIGTERM end the process with status 0.
    """
    exit_code = 0
    rclpy.init(args=args)
    node = None
    try:
        node = make_node()
        # Everything built so far (rclpy, numpy, numba and its kernels: over 100k objects)
        # lives as long as the process: out of the collector's sight, a full collection
        # no longer costs tens of milliseconds in the middle of a message.
        gc.freeze()
        spin_until_shutdown(node)
    except ConfigurationError as error:
        print(f'{program}: error: {error}', file=sys.stderr)
        exit_code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return exit_code


def prepare_process() -> None:
    """
    Set up the node's process: allocator thresholds.

    numpy's BLAS was loaded with this module and keeps its own thread count (the cores):
    the head's one matrix product takes 0.1 ms on two threads here, 0.19 ms on one.
    """
    keep_freed_memory()
