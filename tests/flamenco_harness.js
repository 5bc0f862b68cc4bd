// Runs docs/flamenco/gpis.js under node with stand-ins for the parts of
// Flamenco's job compiler API it uses (author.Task, author.Command, path,
// frameChunker), and prints the compiled tasks as JSON.
const fs = require("fs");
const vm = require("vm");
const nodePath = require("path");

const [script, settingsJson] = process.argv.slice(2);
const tasks = [];
const context = {
    author: {
        Task(name, type) {
            const task = { name, type, commands: [], dependencies: [] };
            task.addCommand = (command) => task.commands.push(command);
            task.addDependency = (other) => task.dependencies.push(other.name);
            return task;
        },
        Command(name, parameters) { return { name, parameters }; },
    },
    path: { join: (...parts) => nodePath.posix.join(...parts) },
    // Flamenco's frameChunker with chunk size 1: "1-3, 7" -> ["1", "2", "3", "7"]
    frameChunker(frames, size) {
        if (size !== 1) throw "the harness only chunks by 1";
        const out = [];
        for (const item of String(frames).split(",")) {
            const [a, b] = item.trim().split("-").map((v) => parseInt(v, 10));
            for (let f = a; f <= (b === undefined ? a : b); f++) out.push(String(f));
        }
        return out;
    },
    print: () => {},
};
vm.createContext(context);
vm.runInContext(fs.readFileSync(script, "utf8"), context);
const job = {
    settings: JSON.parse(settingsJson),
    addTask(task) { tasks.push(task); },
};
vm.runInContext("compileJob", context)(job);
console.log(JSON.stringify(tasks.map(({ name, type, commands, dependencies }) =>
    ({ name, type, commands, dependencies }))));
