// SPDX-License-Identifier: GPL-3.0-or-later
//
// Flamenco job type "GPIS Render": every frame is split into sample ranges
// rendered by separate tasks (python -m operators.cli render --frame N
// --sample-range A:B), and one merge task per frame adds the parts into the
// frame (python -m operators.cli merge), bit for bit the passes of a
// single run. Copy this file into the Manager's "scripts" folder next to
// flamenco-manager and restart it; see docs/flamenco/README.md.

const JOB_TYPE = {
    label: "GPIS Render",
    settings: [
        { key: "frames", type: "string", required: true,
          eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
          evalInfo: { showLinkButton: true, description: "Scene frame range" },
          description: "Frames to render, e.g. '1', '1-48', '3, 5-10'" },
        { key: "samples", type: "int32", required: true,
          eval: "C.scene.gpis_render.samples",
          description: "Camera samples per pixel of every frame" },
        { key: "samples_per_task", type: "int32", default: 64, propargs: { min: 1 },
          description: "Samples rendered by one task (a power of two keeps each part one block)" },
        { key: "render_output_root", type: "string", subtype: "dir_path", required: true,
          visible: "submission", description: "Folder of the frames and their parts" },
        { key: "gpis_root", type: "string", subtype: "dir_path", required: true,
          visible: "submission",
          description: "The GPIS Render source tree on the workers (with its .venv)" },
        { key: "blendfile", type: "string", required: true, visible: "web",
          description: "The .blend file to render" },
    ],
};

// [start, stop) sample ranges of `size` samples covering [0, samples).
function sampleRanges(samples, size) {
    if (!(samples >= 1) || !(size >= 1)) {
        throw `samples (${samples}) and samples_per_task (${size}) must be at least 1`;
    }
    const ranges = [];
    for (let start = 0; start < samples; start += size) {
        ranges.push([start, Math.min(start + size, samples)]);
    }
    return ranges;
}

// The frame numbers of a Flamenco frame list ("1-3, 7" -> [1, 2, 3, 7]).
function frameNumbers(frames) {
    const out = [];
    for (const chunk of frameChunker(frames, 1)) {
        out.push(parseInt(chunk, 10));
    }
    return out;
}

function pad(frame) {
    return String(frame).padStart(4, "0");
}

// One run of "python -m operators.cli ARGS" from the GPIS source tree
// (the module is found from the working folder, which "exec" does not set).
function cliCommand(settings, args) {
    return author.Command("exec", {
        exe: "/bin/sh",
        args: ["-c", 'cd "$0" && exec .venv/bin/python -m operators.cli "$@"',
               settings.gpis_root].concat(args),
    });
}

function compileJob(job) {
    const settings = job.settings;
    const ranges = sampleRanges(settings.samples, settings.samples_per_task);
    for (const frame of frameNumbers(settings.frames)) {
        const folder = path.join(settings.render_output_root, `parts_${pad(frame)}`);
        const merge = author.Task(`merge-${pad(frame)}`, "misc");
        const parts = [];
        for (const [start, stop] of ranges) {
            const part = path.join(folder, `samples_${start}_${stop}.exr`);
            const task = author.Task(`render-${pad(frame)}-${start}-${stop}`, "misc");
            task.addCommand(cliCommand(settings, [
                "render", settings.blendfile, "--frame", String(frame),
                "--samples", String(settings.samples),
                "--sample-range", `${start}:${stop}`, "--out", part]));
            job.addTask(task);
            merge.addDependency(task);
            parts.push(part);
        }
        merge.addCommand(cliCommand(settings, ["merge"].concat(parts, [
            "--out", path.join(settings.render_output_root, `frame_${pad(frame)}.exr`)])));
        job.addTask(merge);
    }
}
