// What both test peers share: arguments, a record of dropped (invalid) inbound messages, JSON lines out.
"use strict";
const util = require("util");

const dropped = [];
const consoleError = console.error;
// vda-5050-lib reports an inbound message that fails its schema validation with console.error and drops it.
console.error = (...args) => {
    dropped.push(util.format(...args));
    consoleError(...args);
};

function args() {
    const [brokerUrl, manufacturer, serialNumber, vdaVersion = "2.0.0"] = process.argv.slice(2);
    if (!brokerUrl || !manufacturer || !serialNumber) {
        throw new Error("usage: node SCRIPT BROKER_URL MANUFACTURER SERIAL [VDA_VERSION]");
    }
    return {
        agvId: { manufacturer, serialNumber },
        clientOptions: { interfaceName: "uagv", transport: { brokerUrl }, vdaVersion },
    };
}

function say(event) {
    process.stdout.write(JSON.stringify(event) + "\n");
}

module.exports = { args, dropped, say };
