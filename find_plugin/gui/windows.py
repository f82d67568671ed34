"""PyMeasure windows for FiND: focus, track and survey (``find-plugin gui [focus|track|survey]``).

Each window is a ``ManagedWindow`` (inputs dock, Queue/Abort, browser, PyMeasure's "Results Graph"
and "Experiment Log") plus one FiND tab from :mod:`find_plugin.procedures.plots`. On top of
PyMeasure's behaviour the windows:

- never reuse a data file: :meth:`FindWindow.queue` always asks ``unique_filename`` for a name that
  does not exist yet (``Results`` on an existing file silently reloads it instead of writing)
  and claims it as the command line does (written under a temporary name, then linked to it: two
  windows, or a window and a command, never get one name);
- run as the command line does (:class:`~.checked_manager.CheckedManager`): one writer per
  output (a run on an output another run holds is refused, naming the holder), every row
  written and checked (a failed write stops the run with one line, not a traceback);
- work with or without the file-input widget (``enable_file_input``);
- tear down cleanly on close: abort a running procedure and wait for it, stop the estimator
  thread, and remove the log handler ``ManagedWindow`` put on the root logger (PyMeasure 0.16
  does neither; see the notes);
- refuse to queue a procedure whose parameters do not validate (``procedure.validate()``), with
  one message naming the parameter and its allowed range;
- Focus only: "Add emitters from file..." queues one FocusProcedure per emitter of an emitter list
  (:meth:`FocusWindow.queue_emitters`, "Go to start" at the emitter's coarse position), because
  PyMeasure's sequencer only builds Cartesian products and cannot pair x, y, z.

Track and survey procedures are imported when their window is made.
"""

from __future__ import annotations

import importlib
import inspect
import logging
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from pymeasure.display.Qt import QtCore, QtWidgets
from pymeasure.display.windows import ManagedWindow
from pymeasure.experiment import Procedure, unique_filename
from pymeasure.experiment.parameters import Parameter

from ..loops import columns as col
from ..procedures.focus import FocusProcedure
from ..procedures.output_files import claim_results
from .checked_manager import install_checked_manager
from .plots import FocusTab, TrackTab
from .results_tab import ResultsTab
from .signals import SignalsClose
from .survey_tab import SurveyTab

log = logging.getLogger(__name__)

#: kind -> (module, class) of the procedure each window runs.
PROCEDURES: dict[str, tuple[str, str]] = {
    "focus": ("find_plugin.procedures.focus", "FocusProcedure"),
    "track": ("find_plugin.procedures.track", "TrackProcedure"),
    "survey": ("find_plugin.procedures.survey", "SurveyProcedure"),
}

#: Seconds ``release()`` waits for an aborted procedure to return.
ABORT_WAIT_S = 10.0

#: Names :meth:`FindWindow.queue` tries before giving up (each taken meanwhile by another run).
CLAIM_TRIES = 100


def load_procedure_class(kind: str) -> type[Procedure]:
    """Return the Procedure class of a window kind ("focus", "track" or "survey")."""
    if kind not in PROCEDURES:
        raise ValueError(f"kind must be one of {sorted(PROCEDURES)}, got {kind!r}")
    module, name = PROCEDURES[kind]
    return getattr(importlib.import_module(module), name)


def parameter_names(cls: type[Procedure]) -> list[str]:
    """Return the Parameter attribute names of a Procedure class in declaration order."""
    names: list[str] = []
    for klass in reversed(inspect.getmro(cls)):
        for name, value in vars(klass).items():
            if isinstance(value, Parameter) and name not in names:
                names.append(name)
    return names


def _file_tag(name: object) -> str:
    """Return ``name`` reduced to file-name-safe characters (empty for no name)."""
    text = "".join(c if (c.isalnum() or c in "-.") else "_" for c in str(name or "").strip())
    return text.strip("._")[:40]


class FindWindow(ManagedWindow):
    """A ``ManagedWindow`` with one FiND tab, safe file naming and a clean teardown.

    ``procedure_class`` defaults to the window kind's procedure; ``inputs`` to all its
    parameters; ``directory`` is where data files go (default: ``./find-data``). Further keyword
    arguments go to ``ManagedWindow`` (e.g. ``enable_file_input=False``).
    """

    kind = "focus"
    title = "FiND"
    file_prefix = "find_"
    x_axis_default = col.ITERATION
    y_axis_default = col.INTENSITY
    #: Parameters shown as columns in the browser (those the procedure has).
    display_candidates: Sequence[str] = ()

    def __init__(self, procedure_class: type[Procedure] | None = None, *,
                 directory: str | os.PathLike | None = None,
                 inputs: Sequence[str] | None = None, displays: Sequence[str] | None = None,
                 tab: ResultsTab | None = None, **kwargs):
        cls = procedure_class if procedure_class is not None else load_procedure_class(self.kind)
        names = parameter_names(cls)
        if inputs is None:
            inputs = names
        if displays is None:
            displays = [n for n in self.display_candidates if n in names] or list(inputs)[:3]
        self.tab = tab if tab is not None else self.make_tab()
        kwargs.setdefault("inputs_in_scrollarea", True)
        kwargs.setdefault("x_axis", self.x_axis_default)
        kwargs.setdefault("y_axis", self.y_axis_default)
        widget_list = tuple(kwargs.pop("widget_list", ())) + (self.tab,)
        super().__init__(cls, inputs=list(inputs), displays=list(displays),
                         widget_list=widget_list, **kwargs)
        self.data_directory = str(Path(directory) if directory is not None
                                  else Path.cwd() / "find-data")
        self._temp_directory: str | None = None
        self._released = False
        if self.enable_file_input:
            self.directory = self.data_directory
            self.filename = self.file_prefix.rstrip("_")
        self.setWindowTitle(self.title)
        self.resize(1280, 860)
        self.tabs.setCurrentWidget(self.tab)
        self.manager.running.connect(self.show_used_parameters)
        self.manager.finished.connect(self.show_used_parameters)

    def make_tab(self) -> ResultsTab:
        """Return the FiND tab of this window."""
        raise NotImplementedError

    def _setup_ui(self) -> None:
        """PyMeasure's widgets, with a :class:`CheckedManager` in place of its Manager."""
        super()._setup_ui()
        install_checked_manager(self).refused.connect(self.show_refused)

    def show_refused(self, experiment, message: str) -> None:
        """Say in the status bar why a run was not started (the log has it too), and leave
        the buttons as after a run that ended."""
        self.statusBar().showMessage(message)
        self.finished(experiment)

    # -- queueing -------------------------------------------------------------------------------
    def new_filename(self, procedure: Procedure) -> str:
        """Return a data file name that does not exist yet (never reuse: Results would reload).

        An emitter run's name carries the emitter's name (``focus_E007_1.csv``).
        """
        tag = _file_tag(getattr(procedure, "emitter_name", ""))
        prefix = self.file_prefix + (f"{tag}_" if tag else "")
        if not self.enable_file_input:
            return unique_filename(self.data_directory, prefix=prefix)
        if not self.store_measurement:
            if self._temp_directory is None:
                self._temp_directory = tempfile.mkdtemp(prefix="find_plugin_")
            return unique_filename(self._temp_directory, prefix=prefix)
        directory = self.directory or self.data_directory
        base = self.file_input.filename_base or self.file_prefix.rstrip("_")
        base = f"{base}_{tag}" if tag else base
        ext = self.file_input.filename_extension
        try:
            return unique_filename(directory, prefix=base, datetimeformat="",
                                   procedure=procedure, ext=ext)
        except KeyError as error:  # an unknown {placeholder} in the template
            log.error("Invalid filename template %r: %s; using %r", base, error, prefix)
        except ValueError as error:  # a Metadata placeholder that is not set before the run
            log.error("Filename template %r cannot be filled before the run: %s", base, error)
        return unique_filename(directory, prefix=prefix, ext=ext)

    def queue(self, procedure: Procedure | None = None):
        """Queue ``procedure`` (default: from the inputs) in a new data file; return the Experiment.

        Works with and without ``enable_file_input`` and accepts ``procedure=`` for the sequencer.
        A procedure whose ``validate()`` fails is not queued: the message (naming the parameter
        and its allowed range) is logged and shown, and None is returned.
        """
        if procedure is None:
            procedure = self.make_procedure()
        validate = getattr(procedure, "validate", None)
        if callable(validate):
            try:
                validate()
            except ValueError as error:
                self.report_invalid(error)
                return None
        for _ in range(CLAIM_TRIES):  # a name another run took meanwhile: ask for the next
            filename = self.new_filename(procedure)
            results = claim_results(procedure, filename)  # sets procedure.output_path
            if results is not None:
                break
        else:
            raise FileExistsError(f"no free data file name near {filename}")
        experiment = self.new_experiment(results)
        self.manager.queue(experiment)
        self.show_used_parameters(experiment)
        return experiment

    def show_used_parameters(self, experiment) -> None:
        """Show in the browser the delta and learning rate the run uses (not 0, "auto").

        At queue time they are resolved from the parameters; once the run has started they
        are those it recorded (after an auto-calibration, the calibrated ones).
        """
        displayed = list(getattr(self.browser, "display_parameters", ()))
        for name, text in used_parameter_texts(experiment.procedure).items():
            if name in displayed:
                experiment.browser_item.setText(displayed.index(name) + 4, text)

    def report_invalid(self, error: Exception) -> None:
        """Log and show (a warning box) why a procedure was not queued."""
        log.error("Not queued: %s", error)
        QtWidgets.QMessageBox.warning(self, "Invalid parameters", str(error))

    # -- teardown -------------------------------------------------------------------------------
    def release(self, wait_s: float = ABORT_WAIT_S) -> None:
        """Abort a running procedure (waiting up to ``wait_s``), stop the estimator thread and
        remove this window's log handler from the root logger. Idempotent."""
        if self._released:
            return
        self._released = True
        app = QtCore.QCoreApplication.instance()
        if self.manager.is_running():
            try:
                self.abort()
            except Exception:  # noqa: BLE001 - teardown must go on
                log.exception("Abort on close failed")
            deadline = time.monotonic() + wait_s
            while self.manager.is_running() and time.monotonic() < deadline:
                if app is not None:
                    app.processEvents(QtCore.QEventLoop.AllEvents, 50)
                time.sleep(0.01)
        self.manager.release_all()
        if getattr(self, "use_estimator", False):
            thread = self.estimator.update_thread
            thread.stop()
            thread.wait(5000)
        logging.getLogger().removeHandler(self.log_widget.handler)
        self.tab.timer.stop()
        if app is not None:
            try:
                app.aboutToQuit.disconnect(self.quit)
            except (RuntimeError, TypeError):
                pass

    def closeEvent(self, event) -> None:  # noqa: N802 - Qt override
        """Release the worker, estimator thread and log handler, then close."""
        self.release()
        super().closeEvent(event)


class FocusWindow(FindWindow):
    """Focus one emitter: intensity, XY/XZ trajectory with the target zone, and the force map.

    Menu "Emitters > Add emitters from file..." queues one run per emitter of a list.
    """

    kind = "focus"
    title = "FiND focus"
    file_prefix = "focus_"
    display_candidates = ("scenario", "seed", "snr", "delta", "learning_rate", "emitter_name")

    def __init__(self, procedure_class=None, **kwargs):
        super().__init__(procedure_class, **kwargs)
        menu = self.menuBar().addMenu("&Emitters")
        self.add_emitters_action = menu.addAction("Add emitters from file...")
        self.add_emitters_action.triggered.connect(self._ask_emitters_file)
        self.manager.failed.connect(self._continue_after_failure)

    def make_tab(self) -> ResultsTab:
        return FocusTab()

    def _ask_emitters_file(self, checked: bool = False) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self, "Emitter list", self.data_directory, "CSV files (*.csv);;All files (*)")
        if not path:
            return
        try:
            self.queue_emitters(path)
        except (OSError, ValueError) as error:
            QtWidgets.QMessageBox.warning(self, "Emitter list", str(error))

    def queue_emitters(self, path: str | os.PathLike, limits_um=None) -> list[Procedure]:
        """Queue one :class:`FocusProcedure` per emitter in ``path``, in file order.

        Each run has "Go to start" on at its emitter's coarse position (µm) and "Emitter name"
        set, so it first travels there in checked transit steps, then focuses; all other
        parameters are the current inputs. ``limits_um`` (lower, upper) goes to
        ``read_emitter_list`` (positions outside are rejected, naming the line and field);
        by default the stage's own travel (:meth:`stage_travel_um`).
        Nothing is queued when the list or the inputs are invalid (ValueError naming the line
        and field, or the parameter). Returns the queued procedures. A run that fails does not
        stall the rest (see :meth:`_continue_after_failure`).
        """
        from ..loops.emitter_listing import read_emitter_list

        if limits_um is None:
            limits_um = self.stage_travel_um()
        targets = read_emitter_list(path, limits_um=limits_um)
        cls = (self.procedure_class if "go_to_start" in parameter_names(self.procedure_class)
               else FocusProcedure)
        values = self.make_procedure().parameter_values()
        procedures: list[Procedure] = []
        for target in targets:
            procedure = cls()
            procedure.set_parameters(values, except_missing=False)
            procedure.set_parameters(emitter_parameters(target.name, target.position_um))
            validate = getattr(procedure, "validate", None)
            if callable(validate):
                validate()  # all or nothing: raise before anything is queued
            procedures.append(procedure)
        for procedure in procedures:
            self.queue(procedure=procedure)
        log.info("Queued %d focus runs from %s", len(procedures), path)
        return procedures

    def stage_travel_um(self):
        """Return the (lower, upper) travel in µm of the stage the inputs name, or None.

        The travel a run on that stage read when it opened it, else read now from the stage,
        opened briefly (only while no run holds it); None when no run knows it yet and one is
        running. Raises ValueError (an OpenError naming the cause) when it cannot be opened.
        """
        current = self.make_procedure()
        address = str(getattr(current, "stage_address", ""))
        for experiment in reversed(self.manager.experiments.queue):
            procedure = experiment.procedure
            travel = getattr(procedure, "travel_um", None)
            if travel is not None and str(getattr(procedure, "stage_address", "")) == address:
                return travel
        if self.manager.is_running() or not callable(getattr(current, "open", None)):
            log.warning("stage travel not known yet: emitter positions are checked at run time")
            return None
        current.validate()
        hardware = current.open()
        try:
            return hardware.stage.limits_um()
        finally:
            hardware.close()

    def _continue_after_failure(self, experiment) -> None:
        """Start the next queued run after a failed emitter run (PyMeasure would stall)."""
        if (bool(getattr(experiment.procedure, "go_to_start", False))
                and not self.manager.is_running() and self.manager.experiments.has_next()):
            self.manager.next()


def used_parameter_texts(procedure: Procedure) -> dict[str, str]:
    """Return the browser texts of "delta" and "learning_rate": the value the run uses, with
    "(auto)" when it came from the theory (the parameter is 0); {} for other procedures."""
    resolve = getattr(procedure, "run_parameters", None)
    if not callable(resolve):
        return {}
    if (bool(getattr(procedure, "auto_calibrate_first", False))
            and getattr(procedure, "auto_calibration", None) is None):
        return {"delta": "auto (after calibration)", "learning_rate": "auto (after calibration)"}
    try:
        params = resolve()
    except ValueError:
        return {}
    texts = {}
    for name, value in (("delta", params.delta), ("learning_rate", params.learning_rate)):
        auto = not float(getattr(procedure, name, 0.0) or 0.0) > 0
        texts[name] = "-" if value is None else f"{value:.3g}" + (" (auto)" if auto else "")
    return texts


def emitter_parameters(name: str, position_um: Sequence[float]) -> dict[str, object]:
    """Return the FocusProcedure parameter values for one listed emitter (µm): go to its
    coarse position first, labelled with its name."""
    x, y, z = (float(v) for v in position_um)
    return {"emitter_name": str(name), "go_to_start": True, "start_x": x, "start_y": y,
            "start_z": z}


class TrackWindow(FindWindow):
    """Track one emitter: rolling, decimated intensity and x, y, z vs time."""

    kind = "track"
    title = "FiND tracking"
    file_prefix = "track_"
    x_axis_default = col.ELAPSED
    y_axis_default = col.INTENSITY
    display_candidates = ("scenario", "seed", "duration", "snr")

    def make_tab(self) -> ResultsTab:
        return TrackTab()


class SurveyWindow(FindWindow):
    """Survey a list of emitters, or the candidates a coarse scan of a region finds: SNR vs
    I_max by outcome, the t_focus histogram, the drift against time and the coarse map."""

    kind = "survey"
    title = "FiND survey"
    file_prefix = "survey_"
    x_axis_default = col.I_MAX
    y_axis_default = col.SNR
    display_candidates = ("scenario", "seed", "emitter_file", "region", "resume_from")

    def __init__(self, procedure_class=None, **kwargs):
        super().__init__(procedure_class, **kwargs)
        self.manager.finished.connect(self.write_report)

    def make_tab(self) -> ResultsTab:
        return SurveyTab()

    def write_report(self, experiment) -> Path | None:
        """Write the HTML report of a survey that finished, as ``find-plugin survey`` does
        (``<stem>_report.html`` beside its CSV, with the coarse map and candidates of a region
        survey: :meth:`SurveyProcedure.write_report`); None when it did not finish (aborted,
        failed) or wrote no CSV. A report that cannot be written is logged, not raised."""
        procedure = experiment.procedure
        write = getattr(procedure, "write_report", None)
        if procedure.status != Procedure.FINISHED or not callable(write):
            return None
        try:
            path = write()
        except (OSError, ValueError) as error:
            log.warning("no survey report written: %s; try find-plugin report %s", error,
                        getattr(procedure, "output_path", "CSV"))
            return None
        if path is not None:
            log.info("wrote the survey report %s", path)
        return path

    def new_curve(self, wdg, results, color=None, **kwargs):
        """PyMeasure's "Results Graph" of a survey: points, not a line through the emitters
        (one row per emitter, in list order, is not a curve)."""
        curve = super().new_curve(wdg, results, color=color, **kwargs)
        if wdg is self.plot_widget:
            curve.setPen(None)
            curve.setSymbol("o")
            curve.setSymbolSize(6)
            curve.setSymbolPen(None)
            curve.setSymbolBrush(curve.color)
        return curve


WINDOWS: dict[str, type[FindWindow]] = {
    "focus": FocusWindow,
    "track": TrackWindow,
    "survey": SurveyWindow,
}


def main(kind: str = "focus", argv: Sequence[str] | None = None) -> int:
    """Open the window of ``kind`` ("focus", "track" or "survey") and run the Qt application.

    Returns the application's exit code; Ctrl-C, SIGTERM and SIGHUP close the application
    cleanly (exit code 130, the command line's "interrupted") instead of raising inside a Qt
    callback, also when they come while the window is still being made.
    """
    if kind not in WINDOWS:
        raise ValueError(f"kind must be one of {sorted(WINDOWS)}, got {kind!r}")
    with SignalsClose() as signals:
        app = QtWidgets.QApplication.instance()
        if app is None:
            app = QtWidgets.QApplication(list(argv) if argv is not None else sys.argv[:1])
        window = WINDOWS[kind]()
        window.show()
        return signals.exec(app)
