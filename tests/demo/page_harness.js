// Runs the web view's page script under Node against a live server, with just enough of a DOM
// for it (elements that keep their text, rows and cells), then prints what the page would show.
const [url, script] = [process.argv[2], require("fs").readFileSync(process.argv[3], "utf8")];

class Element {
  constructor(tag) { this.tag = tag; this.children = []; this.textContent = ""; this.className = ""; this.src = ""; }
  appendChild(c) { this.children.push(c); return c; }
  replaceChildren() { this.children = []; }
  insertRow() { return this.appendChild(new Element("tr")); }
  insertCell() { return this.appendChild(new Element("td")); }
}
const elements = {};
global.document = {
  getElementById: (id) => (elements[id] ??= new Element(id)),
  createElement: (tag) => new Element(tag),
};
const realFetch = fetch;
global.fetch = (path) => realFetch(new URL(path, url));
global.setInterval = () => 0;
eval(script);
setTimeout(() => {
  const rows = elements.robots.children.map((r) => r.children.map((c) => [c.textContent, c.className]));
  console.log(JSON.stringify({
    rows, summary: elements.summary.textContent, telemetry: elements.telemetry.textContent,
    commands: elements.commands.textContent, mapinfo: elements.mapinfo.textContent, mapimg: elements.mapimg.src,
  }));
}, 1000);
